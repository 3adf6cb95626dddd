//! Compares the forecasts of an output bag with a golden one: same topics, same number of
//! messages, same stamps and metadata, depth equal within a tolerance.

use anyhow::{Context, Result};
use defnet_bag::{BagReader, MessageFilter};
use defnet_msgs::defnet_msgs::DepthForecast;
use defnet_msgs::image::Encoding;
use defnet_msgs::sensor_msgs::Image;
use std::collections::BTreeMap;
use std::path::Path;

/// Allowed difference: |a - b| <= abs + rel * |expected|, metres.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Tolerance {
    pub abs: f64,
    pub rel: f64,
}

impl Default for Tolerance {
    /// Covers float reordering across thread counts and CPUs, far below any real change.
    fn default() -> Self {
        Tolerance {
            abs: 1e-3,
            rel: 1e-4,
        }
    }
}

/// Per-topic result.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct TopicDiff {
    pub expected: usize,
    pub actual: usize,
    /// Messages whose stamps, size, encoding or metadata differ.
    pub header_mismatches: usize,
    /// Messages with at least one depth value beyond the tolerance.
    pub value_mismatches: usize,
    /// Largest absolute depth difference over finite pixels, metres.
    pub max_abs_diff: f64,
    /// Pixels finite in one bag and not in the other.
    pub finiteness_mismatches: usize,
    /// First differences, for a person.
    pub examples: Vec<String>,
}

impl TopicDiff {
    pub fn ok(&self) -> bool {
        self.expected == self.actual
            && self.header_mismatches == 0
            && self.value_mismatches == 0
            && self.finiteness_mismatches == 0
    }
}

/// The comparison of two bags.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Comparison {
    pub tolerance: Tolerance,
    pub topics: BTreeMap<String, TopicDiff>,
}

impl Comparison {
    /// Whether everything matched.
    pub fn ok(&self) -> bool {
        !self.topics.is_empty() && self.topics.values().all(TopicDiff::ok)
    }

    pub fn text(&self) -> String {
        let mut s = String::new();
        for (t, d) in &self.topics {
            s += &format!(
                "{} {t}: {} expected, {} actual, max |diff| {:.2e} m, {} header and {} value mismatches\n",
                if d.ok() { "ok  " } else { "FAIL" },
                d.expected,
                d.actual,
                d.max_abs_diff,
                d.header_mismatches,
                d.value_mismatches + d.finiteness_mismatches
            );
            for e in &d.examples {
                s += &format!("       {e}\n");
            }
        }
        if self.topics.is_empty() {
            s += "FAIL no forecast topics in the expected bag\n";
        }
        s += if self.ok() {
            "replay matches the expected bag\n"
        } else {
            "REGRESSION: replay differs from the expected bag\n"
        };
        s
    }
}

/// The depth images of the forecast topics of a bag (those whose names start with one of
/// `prefixes`), in order, per topic.
fn forecasts(bag: &Path, prefixes: &[&str]) -> Result<BTreeMap<String, Vec<(Image, String)>>> {
    let reader = BagReader::open(bag).with_context(|| format!("opening {}", bag.display()))?;
    let mut out: BTreeMap<String, Vec<(Image, String)>> = BTreeMap::new();
    for msg in reader.messages(MessageFilter::all()) {
        let msg = msg?;
        let topic = msg.channel.topic.clone();
        if !prefixes.iter().any(|p| topic.starts_with(&format!("{p}/"))) {
            continue;
        }
        let entry = match msg.channel.schema_name.as_str() {
            "sensor_msgs/msg/Image" => (msg.decode::<Image>()?, String::new()),
            "defnet_msgs/msg/DepthForecast" => {
                let f: DepthForecast = msg.decode()?;
                let meta = format!(
                    "source {} k {} dt {:.6} scale {} range {}..{} model {}",
                    f.source_stamp.as_nanos(),
                    f.horizon_frames,
                    f.horizon_sec,
                    f.scale_mode,
                    f.min_depth,
                    f.max_depth,
                    f.model_id
                );
                (f.depth, meta)
            }
            _ => continue,
        };
        out.entry(topic).or_default().push(entry);
    }
    Ok(out)
}

/// Compares the forecasts of `actual` against `expected`.
pub fn compare(
    actual: &Path,
    expected: &Path,
    prefixes: &[&str],
    tol: Tolerance,
) -> Result<Comparison> {
    let want = forecasts(expected, prefixes)?;
    let got = forecasts(actual, prefixes)?;
    let mut topics = BTreeMap::new();
    for (topic, exp) in &want {
        let empty = Vec::new();
        let act = got.get(topic).unwrap_or(&empty);
        let mut d = TopicDiff {
            expected: exp.len(),
            actual: act.len(),
            ..Default::default()
        };
        for (i, ((e, em), (a, am))) in exp.iter().zip(act).enumerate() {
            let stamp = e.header.stamp.as_nanos();
            if e.header != a.header
                || (e.width, e.height, &e.encoding) != (a.width, a.height, &a.encoding)
                || em != am
            {
                d.header_mismatches += 1;
                if d.examples.len() < 3 {
                    d.examples.push(format!(
                        "#{i}: expected stamp {stamp} {}x{} {} [{em}], got {} {}x{} {} [{am}]",
                        e.width,
                        e.height,
                        e.encoding,
                        a.header.stamp.as_nanos(),
                        a.width,
                        a.height,
                        a.encoding
                    ));
                }
                continue;
            }
            let (Ok(ev), Ok(av)) = (e.to_f32(Encoding::F32C1), a.to_f32(Encoding::F32C1)) else {
                d.header_mismatches += 1;
                continue;
            };
            let mut bad = 0usize;
            for (x, y) in ev.iter().zip(&av) {
                let (x, y) = (*x as f64, *y as f64);
                if x.is_finite() != y.is_finite() {
                    d.finiteness_mismatches += 1;
                    continue;
                }
                if !x.is_finite() {
                    continue;
                }
                let diff = (x - y).abs();
                d.max_abs_diff = d.max_abs_diff.max(diff);
                if diff > tol.abs + tol.rel * x.abs() {
                    bad += 1;
                }
            }
            if bad > 0 {
                d.value_mismatches += 1;
                if d.examples.len() < 3 {
                    d.examples.push(format!(
                        "#{i} (stamp {stamp}): {bad} pixels beyond tolerance"
                    ));
                }
            }
        }
        topics.insert(topic.clone(), d);
    }
    for (topic, act) in &got {
        if !want.contains_key(topic) {
            topics.insert(
                topic.clone(),
                TopicDiff {
                    expected: 0,
                    actual: act.len(),
                    examples: vec!["topic not in the expected bag".into()],
                    ..Default::default()
                },
            );
        }
    }
    Ok(Comparison {
        tolerance: tol,
        topics,
    })
}
