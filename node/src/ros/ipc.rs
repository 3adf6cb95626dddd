//! Publishing forecasts over iceoryx2: each depth map is written into a loaned shared-memory
//! sample (initialised by iceoryx2, then filled from the tensor), then the horizon's event
//! service wakes the subscribers.
// Shared memory is only touched through iceoryx2's initialising writes.
#![forbid(unsafe_code)]

use crate::pipeline::outputs::ForecastOutput;
use anyhow::{anyhow, Result};
use defnet_msgs::ipc::{open_services, DepthEvents, DepthHeader, DepthService, ServiceConfig};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use std::collections::BTreeMap;

struct Horizon {
    publisher: Option<Publisher<ipc::Service, [f32], DepthHeader>>,
    notifier: Notifier<ipc::Service>,
    data: DepthService,
    _events: DepthEvents,
}

/// The iceoryx2 side of the node: one service pair per horizon.
pub struct IpcOutputs {
    horizons: BTreeMap<usize, Horizon>,
    _node: Node<ipc::Service>,
}

impl IpcOutputs {
    /// Creates (or reopens after a crash) the services of `horizons`.
    pub fn new(horizons: &[usize], cfg: &ServiceConfig) -> Result<Self> {
        let node = NodeBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| anyhow!("iceoryx2 node: {e:?}"))?;
        let mut map = BTreeMap::new();
        for &k in horizons {
            let (data, events) =
                open_services(&node, k, cfg).map_err(|e| anyhow!("iceoryx2 service k{k}: {e}"))?;
            let notifier = events
                .notifier_builder()
                .create()
                .map_err(|e| anyhow!("iceoryx2 notifier k{k}: {e:?}"))?;
            map.insert(
                k,
                Horizon {
                    publisher: None,
                    notifier,
                    data,
                    _events: events,
                },
            );
        }
        Ok(IpcOutputs {
            horizons: map,
            _node: node,
        })
    }

    /// Publishes one forecast.
    pub fn publish(&mut self, f: &ForecastOutput) -> Result<()> {
        let h = self
            .horizons
            .get_mut(&f.k)
            .ok_or_else(|| anyhow!("no iceoryx2 service for k{}", f.k))?;
        let n = f.width as usize * f.height as usize;
        if h.publisher.is_none() {
            // Sized by the first forecast; grows (power of two) if the resolution changes.
            h.publisher = Some(
                h.data
                    .publisher_builder()
                    .initial_max_slice_len(n)
                    .allocation_strategy(AllocationStrategy::PowerOfTwo)
                    .create()
                    .map_err(|e| anyhow!("iceoryx2 publisher k{}: {e:?}", f.k))?,
            );
        }
        let publisher = h
            .publisher
            .as_ref()
            .ok_or_else(|| anyhow!("no publisher"))?;
        let mut sample = publisher
            .loan_slice_uninit(n)
            .map_err(|e| anyhow!("iceoryx2 loan k{}: {e:?}", f.k))?;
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
            .map_err(|e| anyhow!("iceoryx2 send k{}: {e:?}", f.k))?;
        h.notifier
            .notify()
            .map_err(|e| anyhow!("iceoryx2 notify k{}: {e:?}", f.k))?;
        Ok(())
    }
}
