//! Temporary: how well the sky head's parallax labels separate true sky from surfaces, with
//! the renderer's flow and with DIS.
use defnet_model::config::ModelConfig;
use defnet_model::data::{dataset_bags, load_sequence_with, relative_pose, DepthLabels};
use defnet_model::geometry::{above_horizon, parallax};
use std::path::Path;
use tch::{Kind, Tensor};
fn main() -> anyhow::Result<()> {
    let split = std::env::args().nth(1).unwrap_or("val".into());
    let n: usize = std::env::args()
        .nth(2)
        .and_then(|v| v.parse().ok())
        .unwrap_or(4);
    let cfg = ModelConfig::tiny(5);
    let min_travel: f64 = std::env::args()
        .nth(3)
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0);
    let th = [0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0];
    for (name, dis) in [
        ("exact", None),
        ("DIS", Some(defnet_flow::DisOptions::NODE)),
    ] {
        // per threshold: sky pixels below, surfaces-above-horizon below
        let mut sky_below = vec![0f64; th.len()];
        let mut surf_below = vec![0f64; th.len()];
        let (mut nsky, mut nsurf) = (0f64, 0f64);
        for bag in dataset_bags(Path::new("/tmp/data"), &split)?.iter().take(n) {
            let seq = load_sequence_with(bag, &cfg, DepthLabels::Load, dis)?;
            let (w, h) = (seq.source_size.0 as i64, seq.source_size.1 as i64);
            assert_eq!((w, h), (cfg.width, cfg.height));
            let k = seq.k.unsqueeze(0);
            let up = above_horizon(&k, h, w, 2.0);
            for t in 0..seq.frames.len() - 1 {
                let Some(p) = relative_pose(&seq, t + 1, t) else {
                    continue;
                };
                let Some(d) = &seq.frames[t].depth_gt else {
                    continue;
                };
                let travel = p.narrow(0, 0, 3).select(1, 3).norm().double_value(&[]);
                if travel < min_travel {
                    continue;
                }
                let d = Tensor::from_slice(d).view([1, 1, h, w]);
                let shown = parallax(&seq.frames[t + 1].flow.unsqueeze(0), &p.unsqueeze(0), &k);
                let sky = d.isinf().to_kind(Kind::Float) * &up;
                let surf = d.lt(80.0).to_kind(Kind::Float) * &up;
                nsky += sky.sum(Kind::Double).double_value(&[]);
                nsurf += surf.sum(Kind::Double).double_value(&[]);
                for (i, &x) in th.iter().enumerate() {
                    let b = shown.lt(x).to_kind(Kind::Float);
                    sky_below[i] += (&b * &sky).sum(Kind::Double).double_value(&[]);
                    surf_below[i] += (&b * &surf).sum(Kind::Double).double_value(&[]);
                }
            }
        }
        println!("{name} ({split}, {n} bags): above-horizon true sky {nsky:.0} px, surfaces < 80 m {nsurf:.0} px");
        for (i, x) in th.iter().enumerate() {
            println!(
                "  parallax < {x:>4} px: sky {:.3}, surfaces {:.3}",
                sky_below[i] / nsky,
                surf_below[i] / nsurf
            );
        }
    }
    Ok(())
}
