//! Publishing forecasts over iceoryx2: each depth map is written into a loaned shared-memory
//! sample (initialised by iceoryx2, then filled from the tensor), then the horizon's event
//! service wakes the subscribers.
// Shared memory is only touched through iceoryx2's initialising writes.
#![forbid(unsafe_code)]

use crate::pipeline::outputs::ForecastOutput;
use anyhow::{anyhow, Context, Result};
use defnet_bag::info::human_size as human;
use defnet_msgs::ipc::{
    open_services, DepthEvents, DepthHeader, DepthService, IpcError, ServiceConfig,
};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use std::collections::BTreeMap;

struct Horizon {
    publisher: Option<Publisher<ipc::Service, [f32], DepthHeader>>,
    /// The publisher could not be created (reported once); this horizon is DDS-only.
    failed: bool,
    notifier: Notifier<ipc::Service>,
    data: DepthService,
    _events: DepthEvents,
}

/// The iceoryx2 side of the node: one service pair per horizon.
pub struct IpcOutputs {
    horizons: BTreeMap<usize, Horizon>,
    cfg: ServiceConfig,
    _node: Node<ipc::Service>,
}

/// Where iceoryx2 keeps its shared memory on Linux.
const SHM_DIR: &str = "/dev/shm";

/// Bytes of shared memory a horizon's service takes for forecasts of `n` depth values: every
/// subscriber's buffer plus the samples in flight, each rounded up to a power of two (the
/// allocation strategy). Measured: 93.2 MB for 1242x375 with the defaults (44 samples of
/// 2 MiB), which this gives within 1 %.
pub fn shm_bytes_per_horizon(n: usize, cfg: &ServiceConfig) -> u64 {
    let samples = cfg.max_subscribers * (cfg.buffer + 1) + 4;
    (samples as u64) * (n.next_power_of_two() as u64) * 4
}

impl IpcOutputs {
    /// Creates (or reopens after a crash) the services of `horizons`.
    pub fn new(horizons: &[usize], cfg: &ServiceConfig) -> Result<Self> {
        let node = NodeBuilder::new()
            .create::<ipc::Service>()
            .map_err(IpcError::from)?;
        let mut map = BTreeMap::new();
        for &k in horizons {
            let (data, events) =
                open_services(&node, k, cfg).with_context(|| format!("iceoryx2, horizon k{k}"))?;
            let notifier = events
                .notifier_builder()
                .create()
                .map_err(IpcError::from)
                .with_context(|| format!("iceoryx2, horizon k{k}"))?;
            map.insert(
                k,
                Horizon {
                    publisher: None,
                    failed: false,
                    notifier,
                    data,
                    _events: events,
                },
            );
        }
        Ok(IpcOutputs {
            horizons: map,
            cfg: *cfg,
            _node: node,
        })
    }

    /// Publishes one forecast.
    pub fn publish(&mut self, f: &ForecastOutput) -> Result<()> {
        let n = f.width as usize * f.height as usize;
        let pending = self
            .horizons
            .values()
            .filter(|h| h.publisher.is_none() && !h.failed)
            .count() as u64;
        let h = self
            .horizons
            .get_mut(&f.k)
            .ok_or_else(|| anyhow!("no iceoryx2 service for k{}", f.k))?;
        if h.failed {
            return Ok(());
        }
        if h.publisher.is_none() {
            // tmpfs hands out its pages lazily: a segment larger than the free space is
            // created without complaint and the process dies of SIGBUS when it first writes
            // past it (measured with a 64 KiB /dev/shm). So the space every horizon still to
            // be created needs is checked first.
            let need = shm_bytes_per_horizon(n, &self.cfg);
            let free = super::shm::free_bytes(SHM_DIR);
            let created = match free {
                Some(b) if b < need * pending => Err(format!(
                    "{pending} horizon(s) need {}",
                    human(need * pending)
                )),
                // Sized by the first forecast; grows (power of two) if the resolution changes.
                _ => h
                    .data
                    .publisher_builder()
                    .initial_max_slice_len(n)
                    .allocation_strategy(AllocationStrategy::PowerOfTwo)
                    .create()
                    .map_err(|e| format!("{:#}", anyhow::Error::from(IpcError::from(e)))),
            };
            match created {
                Ok(p) => h.publisher = Some(p),
                Err(why) => {
                    h.failed = true;
                    let free = free.map_or("an unknown amount".to_string(), human);
                    return Err(anyhow!(
                        "iceoryx2 publisher k{} for {}x{} forecasts not created ({why}): each \
                         horizon needs about {} of {SHM_DIR} (ipc.max_subscribers {} x \
                         (ipc.buffer {} + 1) samples of {}, and a few in flight), and \
                         {SHM_DIR} has {free} free. Docker gives containers 64 MiB: run with \
                         --shm-size (e.g. 512m), or lower ipc.buffer / ipc.max_subscribers, or \
                         set ipc.enabled: false. This horizon goes on over DDS only.",
                        f.k,
                        f.width,
                        f.height,
                        human(need),
                        self.cfg.max_subscribers,
                        self.cfg.buffer,
                        human(n.next_power_of_two() as u64 * 4),
                    ));
                }
            }
        }
        let publisher = h
            .publisher
            .as_ref()
            .ok_or_else(|| anyhow!("no publisher"))?;
        let mut sample = publisher
            .loan_slice_uninit(n)
            .map_err(IpcError::from)
            .with_context(|| format!("iceoryx2, horizon k{}", f.k))?;
        let [fx, fy, cx, cy] = f.intrinsics;
        *sample.user_header_mut() = DepthHeader {
            source_stamp_ns: f.source_stamp_ns,
            target_stamp_ns: f.target_stamp_ns(),
            sequence: f.sequence,
            fx,
            fy,
            cx,
            cy,
            k: f.k as u32,
            width: f.width,
            height: f.height,
            scale_mode: f.scale_mode as u32,
        };
        // Initialised through iceoryx2 (no reference to uninitialised shared memory is
        // ever made), then overwritten in place from the tensor: one memset more than a raw
        // write (tens of microseconds for 2 MiB), no unsafe code.
        let mut sample = sample.write_from_fn(|_| f32::NAN);
        f.copy_depth(sample.payload_mut());
        sample
            .send()
            .map_err(IpcError::from)
            .with_context(|| format!("iceoryx2, horizon k{}", f.k))?;
        h.notifier
            .notify()
            .map_err(IpcError::from)
            .with_context(|| format!("iceoryx2, horizon k{}", f.k))?;
        Ok(())
    }
}
