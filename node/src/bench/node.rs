//! `defnet bench node`, after ros2_benchmark's metrics: a bag is replayed over DDS into a
//! running `defnet node` (a child process) at fixed input rates; per rate it reports the mean
//! output rate, missed forecasts, latency from input stamp to output receipt (p50/p90/p99/
//! max), jitter of the output intervals and the node's CPU use, for the DDS and the iceoryx2
//! output paths side by side. Input stamps are rewritten to the send time, so latency is
//! end to end on one host clock.

use crate::pipeline::diagnostics::Percentiles;
use crate::pipeline::params::NodeParams;
use crate::ros::dds;
use anyhow::{anyhow, bail, Context, Result};
use defnet_msgs::builtin_interfaces::Time;
use defnet_msgs::defnet_msgs::DepthForecast;
use defnet_msgs::ipc::{DepthSubscriber, ServiceConfig};
use defnet_msgs::sensor_msgs::{CameraInfo, Image};
use futures::StreamExt;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// What to run.
#[derive(Debug, Clone)]
pub struct NodeBenchOptions {
    pub bag: PathBuf,
    pub params: PathBuf,
    /// Input rates, Hz; 0 is flat out: closed loop, each frame sent as soon as the previous
    /// one's forecast is back (the node's peak throughput).
    pub rates: Vec<f64>,
    /// Frames sent per rate (the bag is looped).
    pub frames: usize,
    /// Horizon whose outputs are timed.
    pub k: usize,
}

/// One output path at one rate.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PathStats {
    pub received: usize,
    /// Forecasts the node should have made and this path did not deliver.
    pub missed: usize,
    pub output_rate_hz: f64,
    /// Input stamp to receipt, milliseconds.
    pub latency_ms: Percentiles,
    /// Standard deviation of the intervals between outputs, milliseconds.
    pub jitter_ms: f64,
}

/// One rate.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RateStats {
    /// Requested input rate (0: flat out) and the rate achieved by the publisher, Hz.
    pub requested_hz: f64,
    pub input_hz: f64,
    pub frames: usize,
    /// Forecasts expected for the timed horizon (every frame after the first window).
    pub expected: usize,
    pub dds: PathStats,
    pub ipc: PathStats,
    /// The node's CPU time over wall time (1.0 = one core).
    pub node_cpu_cores: f64,
}

type Arrivals = Arc<Mutex<Vec<(i64, i64)>>>;

fn wall_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

fn cpu_seconds(pid: u32) -> Option<f64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the parenthesised command name; utime and stime are the 12th and 13th.
    let rest = s.get(s.rfind(')')? + 2..)?;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    Some(ticks / hz)
}

struct NodeChild(Child);

impl Drop for NodeChild {
    fn drop(&mut self) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe {
            libc::kill(self.0.id() as i32, libc::SIGINT);
        }
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(10) {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.0.kill();
    }
}

fn stats(arrivals: &[(i64, i64)], sent: &[i64], expected: usize) -> PathStats {
    let sent: std::collections::HashSet<i64> = sent.iter().copied().collect();
    let mut mine: Vec<(i64, i64)> = arrivals
        .iter()
        .copied()
        .filter(|(src, _)| sent.contains(src))
        .collect();
    mine.sort_by_key(|a| a.1);
    let lat: Vec<f64> = mine.iter().map(|(s, r)| (r - s) as f64 * 1e-6).collect();
    let gaps: Vec<f64> = mine
        .windows(2)
        .map(|w| (w[1].1 - w[0].1) as f64 * 1e-6)
        .collect();
    let jitter = if gaps.len() > 1 {
        let m = gaps.iter().sum::<f64>() / gaps.len() as f64;
        (gaps.iter().map(|g| (g - m).powi(2)).sum::<f64>() / (gaps.len() - 1) as f64).sqrt()
    } else {
        0.0
    };
    PathStats {
        received: mine.len(),
        missed: expected.saturating_sub(mine.len()),
        // Over the time the outputs flowed (the first window of a run has none).
        output_rate_hz: match (mine.first(), mine.last()) {
            (Some(a), Some(b)) if mine.len() > 1 && b.1 > a.1 => {
                (mine.len() - 1) as f64 / ((b.1 - a.1) as f64 * 1e-9)
            }
            _ => 0.0,
        },
        latency_ms: Percentiles::of(&lat),
        jitter_ms: jitter,
    }
}

/// Runs the benchmark. The node and this process use the params' discovery range
/// (localhost in every shipped config).
pub fn bench_node(opts: &NodeBenchOptions) -> Result<Vec<RateStats>> {
    let params = NodeParams::from_file(&opts.params)?;
    if !params.horizons.contains(&opts.k) {
        bail!("the params do not forecast k={}", opts.k);
    }
    let (info, frames) = crate::replay::load_frames(&opts.bag)?;
    let exe = std::env::current_exe()?;
    let child = Command::new(exe)
        .args(["node", "--params"])
        .arg(&opts.params)
        .env(
            "RUST_LOG",
            std::env::var("RUST_LOG").unwrap_or_else(|_| "warn,rustdds=error".into()),
        )
        .stdout(Stdio::null())
        .spawn()
        .context("starting defnet node")?;
    let child = NodeChild(child);
    let pid = child.0.id();

    let ipc_arrivals: Arrivals = Arc::default();
    let stop = Arc::new(AtomicBool::new(false));
    let ipc_thread = {
        let (arr, stop) = (ipc_arrivals.clone(), stop.clone());
        // Must match the node's service settings, or iceoryx2 refuses to open the service.
        let cfg = ServiceConfig {
            buffer: params.ipc.buffer,
            max_subscribers: params.ipc.max_subscribers,
        };
        let k = opts.k;
        std::thread::spawn(move || -> Result<()> {
            let sub = DepthSubscriber::new(k, &cfg).map_err(|e| anyhow!("iceoryx2: {e}"))?;
            while !stop.load(Ordering::SeqCst) {
                let mut got = Vec::new();
                sub.drain(|h, _| got.push((h.source_stamp_ns, wall_ns())))
                    .map_err(|e| anyhow!("iceoryx2: {e}"))?;
                if got.is_empty() {
                    sub.wait(Duration::from_millis(50))
                        .map_err(|e| anyhow!("iceoryx2: {e}"))?;
                }
                if let Ok(mut a) = arr.lock() {
                    a.extend(got);
                }
            }
            Ok(())
        })
    };

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let result = rt.block_on(async {
        let mut p = params.clone();
        p.node_name = format!("defnet_bench_{}", std::process::id());
        let ctx = dds::context(&p)?;
        let mut node = dds::node(&ctx, &p)?;
        let in_qos = dds::qos(p.qos.input, p.qos.depth);
        let out_qos = dds::qos(p.qos.output, p.qos.depth);
        let pub_of =
            |node: &mut ros2_client::Node, t: &str| -> Result<ros2_client::Publisher<Image>> {
                let topic = dds::topic::<Image>(node, t, &in_qos)?;
                node.create_publisher(&topic, Some(in_qos.clone()))
                    .map_err(|e| anyhow!("publisher {t}: {e:?}"))
            };
        let pi = pub_of(&mut node, &p.topics.image)?;
        // With the built-in flow the node subscribes to no flow: images and camera_info only.
        let builtin = p.flow.builtin().is_some();
        let pf = if builtin {
            None
        } else {
            Some(pub_of(&mut node, &p.topics.flow)?)
        };
        let ti = dds::topic::<CameraInfo>(&node, &p.topics.camera_info, &in_qos)?;
        let pc: ros2_client::Publisher<CameraInfo> = node
            .create_publisher(&ti, Some(in_qos.clone()))
            .map_err(|e| anyhow!("publisher: {e:?}"))?;
        let tf = dds::topic::<DepthForecast>(&node, &p.topics.forecast(opts.k), &out_qos)?;
        let sub: ros2_client::Subscription<DepthForecast> = node
            .create_subscription(&tf, Some(out_qos.clone()))
            .map_err(|e| anyhow!("subscription: {e:?}"))?;
        let dds_arrivals: Arrivals = Arc::default();
        {
            let arr = dds_arrivals.clone();
            tokio::spawn(async move {
                let mut s = std::pin::pin!(sub.async_stream());
                while let Some(r) = s.next().await {
                    if let Ok((m, _)) = r {
                        if let Ok(mut a) = arr.lock() {
                            a.push((m.source_stamp.as_nanos(), wall_ns()));
                        }
                    }
                }
            });
        }
        tokio::time::timeout(Duration::from_secs(60), async {
            pi.wait_for_subscription(&node).await;
            if let Some(pf) = &pf {
                pf.wait_for_subscription(&node).await;
            }
            pc.wait_for_subscription(&node).await;
        })
        .await
        .map_err(|_| anyhow!("the node did not subscribe within 60 s"))?;
        tokio::time::sleep(Duration::from_millis(500)).await;

        let span = frames.len();
        // Frames before the first forecast (the built-in flow has none for the first).
        let first_forecast = if builtin { 10usize } else { 9 };
        let mut out = Vec::new();
        // A warm-up run (discarded), then each rate.
        let mut runs: Vec<(f64, usize, bool)> = vec![(10.0, 20, false)];
        runs.extend(opts.rates.iter().map(|&r| (r, opts.frames, true)));
        for (rate, n, keep) in runs {
            // A 2 s pause between runs: the node sees a gap and restarts its window.
            tokio::time::sleep(Duration::from_secs(2)).await;
            let cpu0 = cpu_seconds(pid);
            let t0 = Instant::now();
            let mut sent = Vec::with_capacity(n);
            for i in 0..n {
                if rate > 0.0 {
                    let due = t0 + Duration::from_secs_f64(i as f64 / rate);
                    tokio::time::sleep_until(due.into()).await;
                }
                let stamp = Time::from_nanos(wall_ns());
                let (mut img, mut fl) = frames[i % span].clone();
                img.header.stamp = stamp;
                fl.header.stamp = stamp;
                let mut ci = info.clone();
                ci.header.stamp = stamp;
                let _ = pc.publish(ci);
                let _ = pi.publish(img);
                if let Some(pf) = &pf {
                    let _ = pf.publish(fl);
                }
                sent.push(stamp.as_nanos());
                if rate <= 0.0 {
                    // Flat out, closed loop: the next frame goes as soon as this one's forecast
                    // is back (window-filling frames have none: a short pause).
                    if i < first_forecast {
                        tokio::time::sleep(Duration::from_millis(30)).await;
                        continue;
                    }
                    let t = Instant::now();
                    let s = stamp.as_nanos();
                    while t.elapsed() < Duration::from_secs(1) {
                        let back = dds_arrivals
                            .lock()
                            .map(|a| a.iter().rev().take(4).any(|x| x.0 == s))
                            .unwrap_or(false);
                        if back {
                            break;
                        }
                        tokio::time::sleep(Duration::from_micros(500)).await;
                    }
                }
            }
            let send_s = t0.elapsed().as_secs_f64();
            tokio::time::sleep(Duration::from_secs(2)).await;
            let wall = t0.elapsed().as_secs_f64();
            let cpu = match (cpu0, cpu_seconds(pid)) {
                (Some(a), Some(b)) => (b - a) / wall,
                _ => f64::NAN,
            };
            if !keep {
                continue;
            }
            let window = first_forecast;
            let expected = n.saturating_sub(window);
            let d = dds_arrivals.lock().map(|a| a.clone()).unwrap_or_default();
            let i = ipc_arrivals.lock().map(|a| a.clone()).unwrap_or_default();
            out.push(RateStats {
                requested_hz: rate,
                input_hz: n as f64 / send_s,
                frames: n,
                expected,
                dds: stats(&d, &sent, expected),
                ipc: stats(&i, &sent, expected),
                node_cpu_cores: cpu,
            });
        }
        Ok::<_, anyhow::Error>(out)
    });
    stop.store(true, Ordering::SeqCst);
    match ipc_thread.join() {
        Ok(Err(e)) => tracing::warn!("iceoryx2 subscriber: {e:#}"),
        Err(_) => tracing::warn!("iceoryx2 subscriber panicked"),
        Ok(Ok(())) => {}
    }
    drop(child);
    result
}

/// The results as a Markdown table.
pub fn markdown(rows: &[RateStats]) -> String {
    let mut s = String::from(
        "| input Hz (achieved) | path | received / expected | output Hz | latency p50 / p90 / p99 / max ms | jitter ms | node CPU (cores) |\n|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let req = if r.requested_hz > 0.0 {
            format!("{:.0}", r.requested_hz)
        } else {
            "flat out".into()
        };
        for (name, p) in [("DDS", &r.dds), ("iceoryx2", &r.ipc)] {
            let l = &p.latency_ms;
            s += &format!(
                "| {req} ({:.1}) | {name} | {} / {} | {:.1} | {:.1} / {:.1} / {:.1} / {:.1} | {:.1} | {:.2} |\n",
                r.input_hz,
                p.received,
                r.expected,
                p.output_rate_hz,
                l.p50,
                l.p90,
                l.p99,
                l.max,
                p.jitter_ms,
                r.node_cpu_cores
            );
        }
    }
    s
}
