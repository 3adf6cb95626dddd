//! `defnet bench node`, after ros2_benchmark's metrics: a bag is replayed over DDS into a
//! running `defnet node` (a child process) at fixed input rates; per rate it reports the mean
//! output rate, missed forecasts, latency from input stamp to output receipt (p50/p90/p99/
//! max), jitter of the output intervals and the node's CPU use, for the DDS and the iceoryx2
//! output paths side by side. Input stamps are rewritten to the send time, so latency is
//! end to end on one host clock.

use crate::bench::peak::{passes, trimmed_mean, PeakSearch};
use crate::pipeline::diagnostics::Percentiles;
use crate::pipeline::params::NodeParams;
use crate::ros::clock::wall_ns;
use crate::ros::dds;
use anyhow::{anyhow, bail, Context, Result};
use defnet_msgs::builtin_interfaces::Time;
use defnet_msgs::defnet_msgs::DepthForecast;
use defnet_msgs::ipc::DepthSubscriber;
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
    /// Search the peak input rate between these bounds first, Hz (ros2_benchmark's
    /// 5 to 100 Hz by default on the command line).
    pub peak: Option<(f64, f64)>,
    /// Runs per fixed rate; from 3 on, the summary drops the best and the worst.
    pub iterations: usize,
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
    pub phase: Phase,
    /// Which iteration of its rate (fixed rates).
    pub iteration: usize,
}

/// Which part of the benchmark a run belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    PeakSearch,
    Fixed,
}

/// The peak search stops when its bracket is this narrow, Hz.
pub const PEAK_RESOLUTION_HZ: f64 = 1.0;

type Arrivals = Arc<Mutex<Vec<(i64, i64)>>>;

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
pub fn bench_node(opts: &NodeBenchOptions) -> Result<NodeBenchReport> {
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
        let cfg = params.ipc.service_config();
        let k = opts.k;
        std::thread::spawn(move || -> Result<()> {
            let sub = DepthSubscriber::new(k, &cfg).context("iceoryx2")?;
            while !stop.load(Ordering::SeqCst) {
                let mut got = Vec::new();
                sub.drain(|h, _| got.push((h.source_stamp_ns, wall_ns())))
                    .context("iceoryx2")?;
                if got.is_empty() {
                    sub.wait(Duration::from_millis(50)).context("iceoryx2")?;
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
        dds::spin(&mut node)?;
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
        let (pi, pf, pc, dds_arrivals, ipc_arrivals, frames, info) =
            (&pi, &pf, &pc, &dds_arrivals, &ipc_arrivals, &frames, &info);
        // One run at `rate` (0: flat out) of `n` frames.
        let run = |rate: f64, n: usize| async move {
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
                if let Some(pf) = pf {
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
            let expected = n.saturating_sub(first_forecast);
            let d = dds_arrivals.lock().map(|a| a.clone()).unwrap_or_default();
            let i = ipc_arrivals.lock().map(|a| a.clone()).unwrap_or_default();
            RateStats {
                requested_hz: rate,
                input_hz: n as f64 / send_s,
                frames: n,
                expected,
                dds: stats(&d, &sent, expected),
                ipc: stats(&i, &sent, expected),
                node_cpu_cores: cpu,
                phase: Phase::Fixed,
                iteration: 0,
            }
        };
        // A warm-up run (discarded), then the peak search, then each rate.
        run(10.0, 20).await;
        let mut out = Vec::new();
        let mut search = opts
            .peak
            .map(|(lo, hi)| PeakSearch::new(lo, hi, PEAK_RESOLUTION_HZ));
        if let Some(search) = &mut search {
            while let Some(rate) = search.next() {
                let mut r = run(rate, opts.frames).await;
                let passed = passes(r.dds.missed, r.expected);
                tracing::info!(
                    rate,
                    missed = r.dds.missed,
                    expected = r.expected,
                    passed,
                    "peak search"
                );
                search.record(rate, passed);
                r.phase = Phase::PeakSearch;
                out.push(r);
            }
        }
        for &rate in &opts.rates {
            for iteration in 0..opts.iterations.max(1) {
                let mut r = run(rate, opts.frames).await;
                r.iteration = iteration;
                out.push(r);
            }
        }
        Ok::<_, anyhow::Error>((out, search))
    });
    stop.store(true, Ordering::SeqCst);
    match ipc_thread.join() {
        Ok(Err(e)) => tracing::warn!("iceoryx2 subscriber: {e:#}"),
        Err(_) => tracing::warn!("iceoryx2 subscriber panicked"),
        Ok(Ok(())) => {}
    }
    drop(child);
    let (runs, search) = result?;
    let summary = summarise(&runs);
    Ok(NodeBenchReport {
        machine: Machine::here(),
        bag: opts.bag.display().to_string(),
        bag_crc32: bag_crc32(&opts.bag)?,
        params_file: opts.params.display().to_string(),
        params,
        frames_per_run: opts.frames,
        iterations: opts.iterations.max(1),
        peak_hz: search.as_ref().and_then(PeakSearch::peak),
        peak_search: search.map(|s| s.tried),
        runs,
        summary,
    })
}

/// Everything a run of `defnet bench node` measured, with the configuration it ran under.
#[derive(Debug, Clone, serde::Serialize)]
pub struct NodeBenchReport {
    pub machine: Machine,
    pub bag: String,
    /// CRC-32 of the bag's files (in name order), hex: which bytes were replayed.
    pub bag_crc32: String,
    pub params_file: String,
    pub params: NodeParams,
    pub frames_per_run: usize,
    pub iterations: usize,
    /// Highest input rate with at most 5 % of the forecasts missed (None: not searched, or
    /// not even the lowest rate).
    pub peak_hz: Option<f64>,
    /// Every rate the search tried and whether it passed.
    pub peak_search: Option<Vec<(f64, bool)>>,
    pub runs: Vec<RateStats>,
    /// Per fixed rate, over its iterations without the best and the worst.
    pub summary: Vec<RateSummary>,
}

/// Where the benchmark ran.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Machine {
    pub cpus: usize,
    pub cpu_model: String,
    /// Whether the CPU runs bf16 natively (None: unknown): bf16 params are only worth
    /// benchmarking where it does.
    pub cpu_native_bf16: Option<bool>,
}

impl Machine {
    fn here() -> Self {
        let cpu = defnet_model::cpu::CpuInfo::here();
        Machine {
            cpus: std::thread::available_parallelism().map_or(0, |n| n.get()),
            cpu_model: cpu.model,
            cpu_native_bf16: cpu.native_bf16,
        }
    }
}

/// One fixed rate over its iterations (trimmed means: best and worst dropped from 3 on).
#[derive(Debug, Clone, serde::Serialize)]
pub struct RateSummary {
    pub requested_hz: f64,
    pub iterations: usize,
    pub input_hz: f64,
    pub dds_missed: f64,
    pub dds_latency_p50_ms: f64,
    pub dds_latency_p99_ms: f64,
    pub ipc_missed: f64,
    pub ipc_latency_p50_ms: f64,
    pub ipc_latency_p99_ms: f64,
    pub node_cpu_cores: f64,
}

fn summarise(runs: &[RateStats]) -> Vec<RateSummary> {
    let mut rates: Vec<f64> = Vec::new();
    for r in runs.iter().filter(|r| r.phase == Phase::Fixed) {
        if !rates.contains(&r.requested_hz) {
            rates.push(r.requested_hz);
        }
    }
    rates
        .into_iter()
        .map(|rate| {
            let of: Vec<&RateStats> = runs
                .iter()
                .filter(|r| r.phase == Phase::Fixed && r.requested_hz == rate)
                .collect();
            let m = |f: &dyn Fn(&RateStats) -> f64| {
                trimmed_mean(&of.iter().map(|r| f(r)).collect::<Vec<_>>()).unwrap_or(f64::NAN)
            };
            RateSummary {
                requested_hz: rate,
                iterations: of.len(),
                input_hz: m(&|r| r.input_hz),
                dds_missed: m(&|r| r.dds.missed as f64),
                dds_latency_p50_ms: m(&|r| r.dds.latency_ms.p50),
                dds_latency_p99_ms: m(&|r| r.dds.latency_ms.p99),
                ipc_missed: m(&|r| r.ipc.missed as f64),
                ipc_latency_p50_ms: m(&|r| r.ipc.latency_ms.p50),
                ipc_latency_p99_ms: m(&|r| r.ipc.latency_ms.p99),
                node_cpu_cores: m(&|r| r.node_cpu_cores),
            }
        })
        .collect()
}

/// CRC-32 over the bytes of a bag's files in name order, hex.
fn bag_crc32(bag: &std::path::Path) -> Result<String> {
    let mut files: Vec<PathBuf> = if bag.is_dir() {
        std::fs::read_dir(bag)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file())
            .collect()
    } else {
        vec![bag.to_path_buf()]
    };
    files.sort();
    let mut h = crc32fast::Hasher::new();
    for f in files {
        h.update(&std::fs::read(&f).with_context(|| format!("reading {}", f.display()))?);
    }
    Ok(format!("{:08x}", h.finalize()))
}

/// The results as a Markdown table.
pub fn markdown(report: &NodeBenchReport) -> String {
    let rows = &report.runs;
    let mut s = String::from(
        "| input Hz (achieved) | path | received / expected | output Hz | latency p50 / p90 / p99 / max ms | jitter ms | node CPU (cores) |\n|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let mut req = if r.requested_hz > 0.0 {
            format!("{:.1}", r.requested_hz)
        } else {
            "flat out".into()
        };
        match r.phase {
            Phase::PeakSearch => req += " (search)",
            Phase::Fixed if report.iterations > 1 => req += &format!(" #{}", r.iteration + 1),
            Phase::Fixed => {}
        }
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
    if let Some(tried) = &report.peak_search {
        let t: Vec<String> = tried
            .iter()
            .map(|(r, ok)| format!("{r:.1} Hz {}", if *ok { "pass" } else { "fail" }))
            .collect();
        s += &format!(
            "\nPeak input rate (at most 5 % of forecasts missed on DDS): {} ({})\n",
            report
                .peak_hz
                .map_or("below the search range".to_string(), |p| format!(
                    "{p:.1} Hz"
                )),
            t.join(", ")
        );
    }
    if report.iterations > 1 {
        s += &format!(
            "\nPer rate over {} iterations, best and worst dropped (from 3 on):\n\n| input Hz | DDS missed | DDS p50 / p99 ms | iceoryx2 missed | iceoryx2 p50 / p99 ms | node CPU |\n|---|---|---|---|---|---|\n",
            report.iterations
        );
        for r in &report.summary {
            s += &format!(
                "| {:.1} | {:.1} | {:.1} / {:.1} | {:.1} | {:.1} / {:.1} | {:.2} |\n",
                r.requested_hz,
                r.dds_missed,
                r.dds_latency_p50_ms,
                r.dds_latency_p99_ms,
                r.ipc_missed,
                r.ipc_latency_p50_ms,
                r.ipc_latency_p99_ms,
                r.node_cpu_cores
            );
        }
    }
    s += &format!(
        "\nMachine: {} ({} CPUs, native bf16: {}); bag {} (crc32 {}), params {}\n",
        report.machine.cpu_model,
        report.machine.cpus,
        defnet_model::cpu::bf16_label(report.machine.cpu_native_bf16),
        report.bag,
        report.bag_crc32,
        report.params_file
    );
    s
}
