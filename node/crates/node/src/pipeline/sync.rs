//! Pairs images and flow fields by `header.stamp` within a tolerance (sans-io).

use super::diagnostics::{Diagnostics, Reason};
use defnet_msgs::sensor_msgs::Image;
use std::collections::BTreeMap;

/// An image and the flow that ends at it.
#[derive(Debug, Clone)]
pub struct Pair {
    /// The image's stamp, nanoseconds.
    pub stamp_ns: i64,
    pub image: Image,
    pub flow: Image,
}

/// Waiting images and flows, keyed by stamp.
#[derive(Debug)]
pub struct InputSync {
    tolerance_ns: i64,
    max_pending: usize,
    images: BTreeMap<i64, Image>,
    flows: BTreeMap<i64, Image>,
}

impl InputSync {
    /// Pairs within `tolerance_ns`; keeps at most `max_pending` unpaired messages per topic.
    pub fn new(tolerance_ns: i64, max_pending: usize) -> Self {
        InputSync {
            tolerance_ns,
            max_pending,
            images: BTreeMap::new(),
            flows: BTreeMap::new(),
        }
    }

    pub fn push_image(&mut self, image: Image, diag: &mut Diagnostics) -> Option<Pair> {
        let stamp = image.header.stamp.as_nanos();
        match take_nearest(&mut self.flows, stamp, self.tolerance_ns) {
            Some(flow) => Some(self.paired(stamp, image, flow, diag)),
            None => {
                insert_bounded(
                    &mut self.images,
                    stamp,
                    image,
                    self.max_pending,
                    "image",
                    diag,
                );
                None
            }
        }
    }

    pub fn push_flow(&mut self, flow: Image, diag: &mut Diagnostics) -> Option<Pair> {
        let stamp = flow.header.stamp.as_nanos();
        match take_nearest(&mut self.images, stamp, self.tolerance_ns) {
            Some(image) => {
                let s = image.header.stamp.as_nanos();
                Some(self.paired(s, image, flow, diag))
            }
            None => {
                insert_bounded(&mut self.flows, stamp, flow, self.max_pending, "flow", diag);
                None
            }
        }
    }

    /// Pending messages older than a new pair will never pair: drop and count them.
    fn paired(&mut self, stamp: i64, image: Image, flow: Image, diag: &mut Diagnostics) -> Pair {
        let limit = stamp - self.tolerance_ns;
        for (what, map) in [("image", &mut self.images), ("flow", &mut self.flows)] {
            let keep = map.split_off(&limit);
            for s in std::mem::replace(map, keep).into_keys() {
                diag.count(
                    Reason::Unpaired,
                    format!("{what} at {s} ns never got its partner"),
                );
            }
        }
        Pair {
            stamp_ns: stamp,
            image,
            flow,
        }
    }

    /// Forgets everything pending (after a jump back in time).
    pub fn clear(&mut self) {
        self.images.clear();
        self.flows.clear();
    }
}

fn take_nearest(map: &mut BTreeMap<i64, Image>, stamp: i64, tol: i64) -> Option<Image> {
    let best = map
        .range(stamp.saturating_sub(tol)..=stamp.saturating_add(tol))
        .min_by_key(|(s, _)| (**s - stamp).abs())
        .map(|(s, _)| *s)?;
    map.remove(&best)
}

fn insert_bounded(
    map: &mut BTreeMap<i64, Image>,
    stamp: i64,
    msg: Image,
    max: usize,
    what: &str,
    diag: &mut Diagnostics,
) {
    if map.insert(stamp, msg).is_some() {
        diag.count(
            Reason::DuplicateStamp,
            format!("second {what} with stamp {stamp} ns"),
        );
    }
    while map.len() > max {
        if let Some((s, _)) = map.pop_first() {
            diag.count(
                Reason::Unpaired,
                format!("{what} at {s} ns never got its partner"),
            );
        }
    }
}
