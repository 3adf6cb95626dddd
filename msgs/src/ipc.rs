//! The forecasts over iceoryx2 shared memory: the sample layout, the service definitions
//! (one place, shared by the node and every consumer, because iceoryx2 refuses to open a
//! service whose settings differ), and a small subscriber for planners.
//!
//! Each horizon k has a publish-subscribe service `defnet/depth/k<k>` carrying a
//! [`DepthHeader`] and the depth as a `[f32]` slice (row-major, metres along the optical
//! axis, NaN where unknown), and an event service of the same name that is notified after
//! every sample so subscribers can sleep instead of polling.
//!
//! A planner on the node's host takes the k=5 forecasts without copying them out of shared
//! memory (with the node's default `ipc.*` settings; the node need not be running yet):
//!
//! ```
//! use defnet_msgs::ipc::{DepthSubscriber, ServiceConfig};
//! use std::time::Duration;
//!
//! # fn main() -> Result<(), defnet_msgs::ipc::IpcError> {
//! let sub = DepthSubscriber::new(5, &ServiceConfig::default())?;
//! // Sleeps until the node notifies a sample (here: no node runs, so it times out).
//! sub.wait(Duration::from_millis(20))?;
//! let n = sub.drain(|header, depth| {
//!     // depth: header.height x header.width metres, row-major; header.target_stamp_ns is
//!     // the time the forecast is for.
//!     assert_eq!(depth.len(), (header.width * header.height) as usize);
//! })?;
//! println!("{n} forecasts waiting");
//! # Ok(())
//! # }
//! ```

use iceoryx2::node::NodeCreationFailure;
use iceoryx2::port::listener::{Listener, ListenerCreateError, ListenerWaitError};
use iceoryx2::port::notifier::{NotifierCreateError, NotifierNotifyError};
use iceoryx2::port::publisher::PublisherCreateError;
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::port::{LoanError, ReceiveError, SendError};
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::service_name::ServiceNameError;
use std::time::Duration;

/// Service name of horizon `k`.
pub fn service_name(k: usize) -> String {
    format!("defnet/depth/k{k}")
}

/// The user header of every depth sample.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct DepthHeader {
    /// Stamp of the newest observed frame t, nanoseconds since the epoch.
    pub source_stamp_ns: i64,
    /// Target stamp t + k * dt, nanoseconds since the epoch (the frame the forecast is for).
    pub target_stamp_ns: i64,
    /// Counts this horizon's forecasts since the node started (1, 2, ...).
    pub sequence: u64,
    /// Pinhole intrinsics at the sample's resolution, pixels (ROS convention).
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Horizon, frames.
    pub k: u32,
    pub width: u32,
    pub height: u32,
    /// `defnet_msgs/DepthForecast` SCALE_* constant.
    pub scale_mode: u32,
}

/// Settings both sides must agree on; the defaults are the node's (`ipc.*`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServiceConfig {
    /// Samples each subscriber buffers; when full the oldest is overwritten.
    pub buffer: usize,
    pub max_subscribers: usize,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            buffer: 4,
            max_subscribers: 8,
        }
    }
}

/// What went wrong over iceoryx2, with the iceoryx2 error as its source.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("creating the iceoryx2 node")]
    Node(#[from] NodeCreationFailure),
    #[error("service name {name:?}")]
    ServiceName {
        name: String,
        #[source]
        source: ServiceNameError,
    },
    #[error("opening the depth service {service}: are the node's and this side's `ipc.*` settings (ServiceConfig) the same?")]
    DepthService {
        service: String,
        #[source]
        source: PublishSubscribeOpenOrCreateError,
    },
    #[error("opening the event service {service}")]
    EventService {
        service: String,
        #[source]
        source: EventOpenOrCreateError,
    },
    #[error("creating the subscriber")]
    Subscriber(#[from] SubscriberCreateError),
    #[error("creating the listener")]
    Listener(#[from] ListenerCreateError),
    #[error("receiving a sample")]
    Receive(#[from] ReceiveError),
    #[error("waiting for a notification")]
    Wait(#[from] ListenerWaitError),
    #[error("creating the publisher")]
    Publisher(#[from] PublisherCreateError),
    #[error("creating the notifier (one publishing node per host: is another defnet node running here?)")]
    Notifier(#[from] NotifierCreateError),
    #[error("loaning a sample")]
    Loan(#[from] LoanError),
    #[error("sending a sample")]
    Send(#[from] SendError),
    #[error("notifying the subscribers")]
    Notify(#[from] NotifierNotifyError),
}

/// The publish-subscribe service of horizon `k`.
pub type DepthService = iceoryx2::service::port_factory::publish_subscribe::PortFactory<
    ipc::Service,
    [f32],
    DepthHeader,
>;
/// The event service of horizon `k`.
pub type DepthEvents = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

/// Opens (or creates) the services of horizon `k`.
pub fn open_services(
    node: &Node<ipc::Service>,
    k: usize,
    cfg: &ServiceConfig,
) -> Result<(DepthService, DepthEvents), IpcError> {
    let service = service_name(k);
    let name: ServiceName =
        service
            .as_str()
            .try_into()
            .map_err(|source| IpcError::ServiceName {
                name: service.clone(),
                source,
            })?;
    let data = node
        .service_builder(&name)
        .publish_subscribe::<[f32]>()
        .user_header::<DepthHeader>()
        .max_publishers(1)
        .max_subscribers(cfg.max_subscribers)
        .subscriber_max_buffer_size(cfg.buffer)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|source| IpcError::DepthService {
            service: service.clone(),
            source,
        })?;
    let events = node
        .service_builder(&name)
        .event()
        .max_notifiers(1)
        .max_listeners(cfg.max_subscribers)
        .open_or_create()
        .map_err(|source| IpcError::EventService { service, source })?;
    Ok((data, events))
}

/// A received forecast, copied out of shared memory.
#[derive(Debug, Clone)]
pub struct DepthFrame {
    pub header: DepthHeader,
    /// `header.height` x `header.width`, row-major, metres.
    pub depth: Vec<f32>,
}

/// Subscribes to one horizon's forecasts.
pub struct DepthSubscriber {
    subscriber: Subscriber<ipc::Service, [f32], DepthHeader>,
    listener: Listener<ipc::Service>,
    _services: (DepthService, DepthEvents),
    _node: Node<ipc::Service>,
}

impl DepthSubscriber {
    /// Connects to horizon `k` (the node need not run yet).
    pub fn new(k: usize, cfg: &ServiceConfig) -> Result<Self, IpcError> {
        let node = NodeBuilder::new().create::<ipc::Service>()?;
        let (data, events) = open_services(&node, k, cfg)?;
        let subscriber = data.subscriber_builder().create()?;
        let listener = events.listener_builder().create()?;
        Ok(DepthSubscriber {
            subscriber,
            listener,
            _services: (data, events),
            _node: node,
        })
    }

    /// Calls `f` with every sample waiting, without copying the depth out of shared memory;
    /// returns how many there were.
    pub fn drain<F: FnMut(&DepthHeader, &[f32])>(&self, mut f: F) -> Result<usize, IpcError> {
        let mut n = 0;
        while let Some(sample) = self.subscriber.receive()? {
            f(sample.user_header(), sample.payload());
            n += 1;
        }
        Ok(n)
    }

    /// Sleeps until the node notifies a new sample, or `timeout`.
    pub fn wait(&self, timeout: Duration) -> Result<(), IpcError> {
        self.listener.timed_wait(|_| {}, timeout)?;
        Ok(())
    }

    /// Waits up to `timeout` for the next forecast (sleeping on the event service) and
    /// returns the newest one waiting, copied.
    pub fn next(&self, timeout: Duration) -> Result<Option<DepthFrame>, IpcError> {
        let mut newest = None;
        self.drain(|h, d| newest = Some((*h, d.to_vec())))?;
        if newest.is_none() {
            self.listener.timed_wait(|_| {}, timeout)?;
            self.drain(|h, d| newest = Some((*h, d.to_vec())))?;
        }
        Ok(newest.map(|(header, depth)| DepthFrame { header, depth }))
    }
}
