//! `defnet node`: the live ROS 2 node. Subscriptions run on tokio and feed the front end;
//! the model runs on its own thread, which never waits on I/O and, when it falls behind,
//! encodes every queued frame but forecasts only the newest window.

use super::clock::NodeClock;
use super::dds;
use super::ipc::IpcOutputs;
use super::recorder::{RecordSender, Recorder};
use crate::pipeline::diagnostics::{Diagnostics, Reason};
use crate::pipeline::frontend::Frontend;
use crate::pipeline::params::{NodeParams, QosParam};
use crate::pipeline::queue::FrameQueue;
use crate::pipeline::supervisor::Supervisor;
use crate::pipeline::{frontend_for, load_backend};
use anyhow::{Context, Result};
use defnet_bag::QosProfile as BagQos;
use defnet_msgs::builtin_interfaces::Time;
use defnet_msgs::defnet_msgs::DepthForecast;
use defnet_msgs::diagnostic_msgs::DiagnosticArray;
use defnet_msgs::rosgraph_msgs::Clock;
use defnet_msgs::sensor_msgs::{CameraInfo, Image, PointCloud2};
use defnet_msgs::topics;
use futures::StreamExt;
use ros2_client::{Publisher, Subscription};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// How the node runs besides its parameters.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Record inputs and outputs to this bag.
    pub record: Option<PathBuf>,
    /// Stop after this long (tests, benchmarks); `None`: until SIGINT/SIGTERM.
    pub duration: Option<Duration>,
}

/// State shared by the transport tasks and the model thread.
struct Shared {
    front: Mutex<Frontend>,
    diag: Mutex<Diagnostics>,
    queue: Mutex<FrameQueue>,
    ready: Condvar,
    stop: AtomicBool,
    /// Publish `/diagnostics` now (a model failure must not wait for the period).
    diag_now: tokio::sync::Notify,
    /// Why the node must stop with an error (the model failed under `on_model_failure:
    /// exit`); `fatal_now` wakes the main task.
    fatal: Mutex<Option<String>>,
    fatal_now: tokio::sync::Notify,
    /// When the last periodic diagnostics went out, on the node's clock (ns; None: never).
    last_report_ns: Mutex<Option<i64>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic elsewhere must not take the node down with poisoned locks.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Wall time for recording log times, nanoseconds.
fn now_ns() -> u64 {
    u64::try_from(super::clock::wall_ns()).unwrap_or(0)
}

/// Environment variable for tests: the model thread panics at this frame (1-based), as a
/// libtorch error would, to exercise `on_model_failure`.
pub const INJECT_PANIC_ENV: &str = "DEFNET_TEST_MODEL_PANIC_AT_FRAME";

/// Runs the node until SIGINT/SIGTERM (or `opts.duration`); an error when the model failed
/// and `on_model_failure` is `exit`.
pub fn run(params: NodeParams, opts: RunOptions) -> Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(run_async(params, opts))
}

async fn run_async(p: NodeParams, opts: RunOptions) -> Result<()> {
    // Weights first: a bad path fails before anything joins the graph.
    let mut backend = load_backend(&p)?;
    if let Some(n) = std::env::var(INJECT_PANIC_ENV)
        .ok()
        .and_then(|v| v.parse().ok())
    {
        tracing::warn!("{INJECT_PANIC_ENV}: the model will panic at frame {n}");
        backend.inject_panic_at_frame(Some(n));
    }
    let shared = Arc::new(Shared {
        front: Mutex::new(frontend_for(&p, &backend)?),
        diag: Mutex::new(Diagnostics::new()),
        queue: Mutex::new(FrameQueue::new(p.max_queue)),
        ready: Condvar::new(),
        stop: AtomicBool::new(false),
        diag_now: tokio::sync::Notify::new(),
        fatal: Mutex::new(None),
        fatal_now: tokio::sync::Notify::new(),
        last_report_ns: Mutex::new(None),
    });
    let supervisor = {
        let p = p.clone();
        Supervisor::new(
            backend,
            p.on_model_failure,
            Box::new(move || load_backend(&p)),
        )
    };
    let recorder = opts
        .record
        .as_deref()
        .map(|path| Recorder::start(path, p.record.max_queue_bytes))
        .transpose()?;
    let rec = recorder.as_ref().and_then(Recorder::sender);

    let ctx = dds::context(&p)?;
    let mut node = dds::node(&ctx, &p)?;
    let in_qos = dds::qos(p.qos.input, p.qos.depth);
    let out_qos = dds::qos(p.qos.output, p.qos.depth);
    let sub = |node: &mut ros2_client::Node, name: &str| -> Result<Subscription<Image>> {
        let t = dds::topic::<Image>(node, name, &in_qos)?;
        node.create_subscription(&t, Some(in_qos.clone()))
            .map_err(|e| anyhow::anyhow!("subscribing {name}: {e:?}"))
    };
    let image_sub = sub(&mut node, &p.topics.image)?;
    // Built-in flow: no flow subscription; optionally the computed flow is published instead.
    let builtin = p.flow.builtin().is_some();
    let flow_sub = if builtin {
        None
    } else {
        Some(sub(&mut node, &p.topics.flow)?)
    };
    let flow_pub: Option<Arc<Publisher<Image>>> = if builtin && p.flow.publish {
        let t = dds::output_topic::<Image>(&ctx, &node, &p.topics.flow, &out_qos)?;
        Some(Arc::new(
            node.create_publisher(&t, Some(out_qos.clone()))
                .map_err(|e| anyhow::anyhow!("publisher {}: {e:?}", p.topics.flow))?,
        ))
    } else {
        None
    };
    let info_topic = dds::topic::<CameraInfo>(&node, &p.topics.camera_info, &in_qos)?;
    let info_sub: Subscription<CameraInfo> = node
        .create_subscription(&info_topic, Some(in_qos.clone()))
        .map_err(|e| anyhow::anyhow!("subscribing {}: {e:?}", p.topics.camera_info))?;

    let mut outputs = BTreeMap::new();
    for &k in &p.horizons {
        let ti = dds::output_topic::<Image>(&ctx, &node, &p.topics.depth(k), &out_qos)?;
        let tf = dds::output_topic::<DepthForecast>(&ctx, &node, &p.topics.forecast(k), &out_qos)?;
        let pi: Publisher<Image> = node
            .create_publisher(&ti, Some(out_qos.clone()))
            .map_err(|e| anyhow::anyhow!("publisher {}: {e:?}", p.topics.depth(k)))?;
        let pf: Publisher<DepthForecast> = node
            .create_publisher(&tf, Some(out_qos.clone()))
            .map_err(|e| anyhow::anyhow!("publisher {}: {e:?}", p.topics.forecast(k)))?;
        let tc =
            dds::output_topic::<CameraInfo>(&ctx, &node, &p.topics.depth_camera_info(k), &out_qos)?;
        let pc: Publisher<CameraInfo> = node
            .create_publisher(&tc, Some(out_qos.clone()))
            .map_err(|e| anyhow::anyhow!("publisher {}: {e:?}", p.topics.depth_camera_info(k)))?;
        let pp: Option<Publisher<PointCloud2>> = if p.points.enabled {
            let tp = dds::output_topic::<PointCloud2>(&ctx, &node, &p.topics.points(k), &out_qos)?;
            Some(
                node.create_publisher(&tp, Some(out_qos.clone()))
                    .map_err(|e| anyhow::anyhow!("publisher {}: {e:?}", p.topics.points(k)))?,
            )
        } else {
            None
        };
        outputs.insert(k, (pi, pf, pc, pp));
    }
    // With use_sim_time, /clock drives the diagnostics (rclcpp's ClockQoS: best effort, last 1).
    let clock = NodeClock::new(p.use_sim_time);
    let clock_sub: Option<Subscription<Clock>> = if p.use_sim_time {
        let cq = dds::qos(QosParam::SensorData, 1);
        let tclk = dds::topic::<Clock>(&node, topics::CLOCK, &cq)?;
        Some(
            node.create_subscription(&tclk, Some(cq))
                .map_err(|e| anyhow::anyhow!("subscribing {}: {e:?}", topics::CLOCK))?,
        )
    } else {
        None
    };
    let diag_qos = dds::qos(QosParam::Reliable, topics::DIAGNOSTICS_DEPTH);
    let td = dds::output_topic::<DiagnosticArray>(&ctx, &node, &p.topics.diagnostics, &diag_qos)?;
    let diag_pub: Arc<Publisher<DiagnosticArray>> = node
        .create_publisher(&td, Some(diag_qos))
        .map(Arc::new)
        .map_err(|e| anyhow::anyhow!("publisher {}: {e:?}", p.topics.diagnostics))?;
    dds::spin(&mut node)?;

    let model = {
        let (shared, p, rec) = (shared.clone(), p.clone(), rec.clone());
        std::thread::Builder::new()
            .name("defnet-model".into())
            .spawn(move || model_thread(supervisor, outputs, shared, &p, rec))?
    };

    let in_bag_qos = p.qos.input.bag_profile(p.qos.depth);
    let mut tasks = Vec::new();
    if let Some(clock_sub) = clock_sub {
        let (clock, shared) = (clock.clone(), shared.clone());
        tasks.push(tokio::spawn(async move {
            let mut stream = std::pin::pin!(clock_sub.async_stream());
            while let Some(r) = stream.next().await {
                match r {
                    Ok((m, _)) => clock.set(m.clock.as_nanos()),
                    Err(e) => lock(&shared.diag).count(
                        Reason::MalformedCdr,
                        format!("message on {} dropped: {e:?}", topics::CLOCK),
                    ),
                }
            }
        }));
    }

    let subs = std::iter::once((image_sub, p.topics.image.clone(), false))
        .chain(flow_sub.map(|s| (s, p.topics.flow.clone(), true)));
    for (sub, topic, is_flow) in subs {
        let (shared, rec, in_bag_qos) = (shared.clone(), rec.clone(), in_bag_qos.clone());
        let (flow_pub, flow_topic) = (flow_pub.clone(), p.topics.flow.clone());
        let out_bag_qos = p.qos.output.bag_profile(p.qos.depth);
        tasks.push(tokio::spawn(async move {
            let mut stream = std::pin::pin!(sub.async_stream());
            while let Some(r) = stream.next().await {
                let received = Instant::now();
                match r {
                    Ok((msg, _)) => {
                        if let Some(rec) = &rec {
                            rec.send(&topic, in_bag_qos.clone(), now_ns(), &msg);
                        }
                        let (frame, estimated) = {
                            let mut front = lock(&shared.front);
                            let mut diag = lock(&shared.diag);
                            let frame = if is_flow {
                                front.flow_in(msg, received, &mut diag)
                            } else {
                                front.image_in(msg, received, &mut diag)
                            };
                            (frame, front.take_estimated_flow())
                        };
                        if let (Some(flow), Some(publisher)) = (estimated, &flow_pub) {
                            if let Some(rec) = &rec {
                                rec.send(&flow_topic, out_bag_qos.clone(), now_ns(), &flow);
                            }
                            if let Err(e) = publisher.publish(flow) {
                                lock(&shared.diag)
                                    .count(Reason::PublishFailed, format!("{flow_topic}: {e:?}"));
                            }
                        }
                        if let Some(f) = frame {
                            let mut diag = lock(&shared.diag);
                            lock(&shared.queue).push(f, &mut diag);
                            drop(diag);
                            shared.ready.notify_one();
                        }
                    }
                    Err(e) => lock(&shared.diag).count(
                        Reason::MalformedCdr,
                        format!("message on {topic} dropped: {e:?}"),
                    ),
                }
            }
        }));
    }
    {
        let (shared, rec, topic) = (shared.clone(), rec.clone(), p.topics.camera_info.clone());
        tasks.push(tokio::spawn(async move {
            let mut stream = std::pin::pin!(info_sub.async_stream());
            while let Some(r) = stream.next().await {
                match r {
                    Ok((msg, _)) => {
                        if let Some(rec) = &rec {
                            rec.send(&topic, in_bag_qos.clone(), now_ns(), &msg);
                        }
                        // Lock order everywhere: front, then diag, then queue.
                        let mut front = lock(&shared.front);
                        let mut diag = lock(&shared.diag);
                        let held = front.camera_info_in(msg, &mut diag);
                        if !held.is_empty() {
                            let mut queue = lock(&shared.queue);
                            for f in held {
                                queue.push(f, &mut diag);
                            }
                            drop((queue, diag));
                            shared.ready.notify_one();
                        }
                    }
                    Err(e) => lock(&shared.diag).count(
                        Reason::MalformedCdr,
                        format!("message on {topic} dropped: {e:?}"),
                    ),
                }
            }
        }));
    }
    {
        let (shared, rec, p) = (shared.clone(), rec.clone(), p.clone());
        let (clock, diag_pub) = (clock.clone(), diag_pub.clone());
        tasks.push(tokio::spawn(async move {
            let period = Duration::from_secs_f64(p.diagnostics_period_s);
            // Sim time: look at the clock often and report when a period of it has passed
            // (a bag played at half speed reports every two wall seconds, a paused one never).
            let mut tick = tokio::time::interval(if clock.is_sim() {
                period.min(Duration::from_millis(50))
            } else {
                period
            });
            tick.tick().await;
            let mut last_report: Option<i64> = None;
            loop {
                let urgent = tokio::select! {
                    _ = tick.tick() => false,
                    _ = shared.diag_now.notified() => true,
                };
                let now = clock.now_ns();
                let mut period_s = p.diagnostics_period_s;
                if !clock.is_sim() && !urgent {
                    last_report = Some(now);
                }
                if clock.is_sim() {
                    if !clock.started() && !urgent {
                        continue;
                    }
                    let since = last_report.map(|l| now.saturating_sub(l));
                    match since {
                        // A jump back (a bag loop) starts the periods again.
                        Some(d) if d < 0 => {
                            last_report = Some(now);
                            continue;
                        }
                        Some(d) if d as f64 * 1e-9 >= p.diagnostics_period_s => {
                            period_s = d as f64 * 1e-9;
                        }
                        _ if urgent => {}
                        None => {
                            last_report = Some(now);
                            continue;
                        }
                        Some(_) => continue,
                    }
                    if !urgent {
                        last_report = Some(now);
                    }
                }
                *lock(&shared.last_report_ns) = last_report;
                let stamp = Time::from_nanos(now);
                let report = {
                    let mut diag = lock(&shared.diag);
                    if let Some(rec) = &rec {
                        diag.count_up_to(
                            Reason::RecordDropped,
                            rec.dropped(),
                            "recorder over its byte budget (record.max_queue_bytes): messages not recorded",
                        );
                    }
                    diag.report(stamp, period_s, &p.node_name)
                };
                send_diagnostics(report, rec.as_ref(), &diag_pub, &p.topics.diagnostics);
            }
        }));
    }
    tracing::info!(
        node = %format!("{}/{}", p.namespace.trim_end_matches('/'), p.node_name),
        range = ?dds::effective_range(&p),
        image = %p.topics.image,
        flow = %if builtin { "built in (DIS)".to_string() } else { p.topics.flow.clone() },
        "node running"
    );
    wait_for_stop(opts.duration, &shared.fatal_now).await?;
    tracing::info!("stopping");
    if lock(&shared.fatal).is_some() {
        // Let the diagnostics task publish the ERROR before it is stopped.
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    shared.stop.store(true, Ordering::SeqCst);
    shared.ready.notify_all();
    for t in &tasks {
        t.abort();
    }
    for t in tasks {
        let _ = t.await;
    }
    let model = tokio::task::spawn_blocking(move || model.join()).await?;
    if model.is_err() {
        tracing::error!("model thread panicked");
    }
    // A last report with the final counters, so that a recording (and a subscriber) sees
    // how the run ended even when sim time stopped with its bag.
    {
        let now = clock.now_ns();
        let since = lock(&shared.last_report_ns).map(|l| now.saturating_sub(l));
        let period_s = since
            .filter(|d| *d > 0)
            .map_or(p.diagnostics_period_s, |d| (d as f64 * 1e-9).max(1e-3));
        let report = lock(&shared.diag).report(Time::from_nanos(now), period_s, &p.node_name);
        send_diagnostics(report, rec.as_ref(), &diag_pub, &p.topics.diagnostics);
    }
    drop(rec);
    if let Some(r) = recorder {
        r.finish()?;
    }
    let fatal = lock(&shared.fatal).take();
    let d = lock(&shared.diag);
    let lat = d.latency_total();
    tracing::info!(
        frames = d.frames_in,
        forecasts = d.forecasts_out,
        latency_p50_ms = format!("{:.1}", lat.p50 * 1e3),
        latency_p99_ms = format!("{:.1}", lat.p99 * 1e3),
        "node stopped"
    );
    match fatal {
        Some(why) => Err(anyhow::anyhow!("{why} (on_model_failure: exit)")),
        None => Ok(()),
    }
}

async fn wait_for_stop(duration: Option<Duration>, fatal: &tokio::sync::Notify) -> Result<()> {
    use tokio::signal::unix::{signal, SignalKind};
    let mut term = signal(SignalKind::terminate()).context("SIGTERM handler")?;
    let mut int = signal(SignalKind::interrupt()).context("SIGINT handler")?;
    let timer = async {
        match duration {
            Some(d) => tokio::time::sleep(d).await,
            None => std::future::pending().await,
        }
    };
    tokio::select! {
        _ = term.recv() => {},
        _ = int.recv() => {},
        _ = timer => {},
        _ = fatal.notified() => {},
    }
    Ok(())
}

/// Records (with `--record`) and publishes one diagnostics report on `topic`.
fn send_diagnostics(
    report: DiagnosticArray,
    rec: Option<&RecordSender>,
    publisher: &Publisher<DiagnosticArray>,
    topic: &str,
) {
    if let Some(rec) = rec {
        rec.send(
            topic,
            BagQos::reliable(topics::DIAGNOSTICS_DEPTH as u32),
            now_ns(),
            &report,
        );
    }
    if let Err(e) = publisher.publish(report) {
        tracing::warn!("publishing diagnostics: {e:?}");
    }
}

/// Per horizon: depth image, DepthForecast, the depth image's CameraInfo and (with
/// `points.enabled`) its point cloud.
type OutputPublishers = BTreeMap<
    usize,
    (
        Publisher<Image>,
        Publisher<DepthForecast>,
        Publisher<CameraInfo>,
        Option<Publisher<PointCloud2>>,
    ),
>;

fn model_thread(
    mut supervisor: Supervisor,
    outputs: OutputPublishers,
    shared: Arc<Shared>,
    p: &NodeParams,
    rec: Option<RecordSender>,
) {
    let mut ipc = if p.ipc.enabled {
        let cfg = p.ipc.service_config();
        match IpcOutputs::new(&p.horizons, &cfg) {
            Ok(i) => Some(i),
            Err(e) => {
                tracing::error!("iceoryx2 outputs disabled: {e:#}");
                None
            }
        }
    } else {
        None
    };
    let out_bag_qos = p.qos.output.bag_profile(p.qos.depth);
    let mut reported_failures = 0;
    loop {
        let frames = {
            let mut q = lock(&shared.queue);
            while q.is_empty() && !shared.stop.load(Ordering::SeqCst) {
                q = shared.ready.wait(q).unwrap_or_else(|e| e.into_inner());
            }
            if shared.stop.load(Ordering::SeqCst) {
                return;
            }
            q.take()
        };
        let done = match supervisor.run(frames, &shared.diag) {
            Ok(done) => done,
            Err(e) => {
                // Reported (log, counter) by the supervisor; publish the ERROR now and stop.
                *lock(&shared.fatal) = Some(e.to_string());
                shared.diag_now.notify_one();
                shared.fatal_now.notify_one();
                return;
            }
        };
        if lock(&shared.diag).get(Reason::ModelFailure) > reported_failures {
            reported_failures = lock(&shared.diag).get(Reason::ModelFailure);
            shared.diag_now.notify_one();
        }
        {
            let mut diag = lock(&shared.diag);
            for (reason, detail) in done.dropped {
                diag.count(reason, detail);
            }
        }
        for f in &done.outputs {
            if let Some((pi, pf, pc, pp)) = outputs.get(&f.k) {
                // Copied out of the tensor once, for the image and the cloud.
                let depth = f.depth_values();
                let img = f.image_msg_of(&depth);
                let fc = f.forecast_msg_with(img.clone());
                let info = f.camera_info_msg();
                // The forecast's own size and intrinsics: an error here is a bug, not input.
                let points =
                    pp.as_ref()
                        .and_then(|_| match f.points_msg(&depth, &p.points.options()) {
                            Ok(c) => Some(c),
                            Err(e) => {
                                tracing::error!("point cloud of k={}: {e}", f.k);
                                None
                            }
                        });
                if let Some(rec) = &rec {
                    let t = now_ns();
                    rec.send(&p.topics.depth(f.k), out_bag_qos.clone(), t, &img);
                    rec.send(&p.topics.forecast(f.k), out_bag_qos.clone(), t, &fc);
                    rec.send(
                        &p.topics.depth_camera_info(f.k),
                        out_bag_qos.clone(),
                        t,
                        &info,
                    );
                    if let Some(c) = &points {
                        rec.send(&p.topics.points(f.k), out_bag_qos.clone(), t, c);
                    }
                }
                // The camera_info first: a consumer pairing by stamp has it when the image comes.
                let failed = |topic: String, e: String| {
                    lock(&shared.diag).count(Reason::PublishFailed, format!("{topic}: {e}"));
                };
                if let Err(e) = pc.publish(info) {
                    failed(p.topics.depth_camera_info(f.k), format!("{e:?}"));
                }
                if let Err(e) = pi.publish(img) {
                    failed(p.topics.depth(f.k), format!("{e:?}"));
                }
                if let Err(e) = pf.publish(fc) {
                    failed(p.topics.forecast(f.k), format!("{e:?}"));
                }
                if let (Some(pp), Some(c)) = (pp, points) {
                    if let Err(e) = pp.publish(c) {
                        failed(p.topics.points(f.k), format!("{e:?}"));
                    }
                }
            }
            if let Some(i) = &mut ipc {
                if let Err(e) = i.publish(f) {
                    tracing::error!("iceoryx2: {e:#}");
                }
            }
            lock(&shared.diag).forecast_out(f.received.elapsed().as_secs_f64());
        }
    }
}
