//! Procedural textures with analytic anti-aliasing: every pattern is filtered to the pixel
//! footprint (metres per pixel at the hit), so a surface looks the same from frame to frame and
//! photometric matching across frames is well posed.

/// RGB in [0, 1].
pub type Rgb = [f64; 3];

fn hash(x: i64, y: i64, seed: u64) -> f64 {
    // splitmix64 over the lattice coordinates.
    let mut z = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ seed.wrapping_mul(0x1656_67B1_9E37_79F9);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

fn smooth(t: f64) -> f64 {
    t * t * (3.0 - 2.0 * t)
}

/// Value noise in [0, 1] with unit lattice spacing.
pub fn value_noise(x: f64, y: f64, seed: u64) -> f64 {
    let (xf, yf) = (x.floor(), y.floor());
    let (ix, iy) = (xf as i64, yf as i64);
    let (tx, ty) = (smooth(x - xf), smooth(y - yf));
    let a = hash(ix, iy, seed);
    let b = hash(ix + 1, iy, seed);
    let c = hash(ix, iy + 1, seed);
    let d = hash(ix + 1, iy + 1, seed);
    let top = a + (b - a) * tx;
    let bottom = c + (d - c) * tx;
    top + (bottom - top) * ty
}

/// How much of a pattern with `freq` cycles per metre survives at `footprint` metres per
/// pixel: 1 well below the Nyquist limit, fading to 0 at it.
fn lod(freq: f64, footprint: f64) -> f64 {
    let cycles_per_pixel = freq * footprint;
    (2.0 - 4.0 * cycles_per_pixel).clamp(0.0, 1.0)
}

/// Fractal noise centred on 0 (roughly in [-0.5, 0.5]) from `base_freq` cycles per metre up.
pub fn fbm(x: f64, y: f64, base_freq: f64, octaves: u32, footprint: f64, seed: u64) -> f64 {
    let (mut sum, mut amp, mut freq) = (0.0, 0.5, base_freq);
    for o in 0..octaves {
        let w = lod(freq, footprint);
        if w == 0.0 {
            break;
        }
        sum += w
            * amp
            * (value_noise(x * freq, y * freq, seed.wrapping_add(o as u64 * 7919)) - 0.5)
            * 2.0;
        amp *= 0.5;
        freq *= 2.0;
    }
    sum
}

/// Coverage in [0, 1] of the band `|d| < half_width` (metres), box-filtered over `footprint`.
pub fn band(d: f64, half_width: f64, footprint: f64) -> f64 {
    let f = footprint.max(1e-6);
    let edge = |x: f64| ((x / f) + 0.5).clamp(0.0, 1.0);
    (edge(half_width - d) + edge(half_width + d) - 1.0).clamp(0.0, 1.0)
}

/// Coverage of the cells of a grid of period `period` whose fraction `fill` lies inside a
/// rectangle starting at 0: for windows, tiles and dashes.
pub fn grid_cell(x: f64, period: f64, fill: f64, footprint: f64) -> f64 {
    let half = 0.5 * fill * period;
    let centre = (x / period).floor() * period + 0.5 * period;
    let w = band(x - centre, half, footprint);
    // Patterns finer than the footprint average to their fill ratio.
    let l = lod(1.0 / period, footprint);
    l * w + (1.0 - l) * fill
}

pub fn mix(a: Rgb, b: Rgb, t: f64) -> Rgb {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

pub fn scale(a: Rgb, s: f64) -> Rgb {
    [a[0] * s, a[1] * s, a[2] * s]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_and_continuous() {
        for i in 0..1000 {
            let x = i as f64 * 0.137;
            let v = value_noise(x, -x * 0.7, 3);
            assert!((0.0..=1.0).contains(&v));
            let dv = (value_noise(x + 1e-6, -x * 0.7, 3) - v).abs();
            assert!(dv < 1e-4);
        }
    }

    #[test]
    fn band_is_box_filtered() {
        assert_eq!(band(0.0, 1.0, 0.01), 1.0);
        assert_eq!(band(2.0, 1.0, 0.01), 0.0);
        assert!((band(1.0, 1.0, 0.1) - 0.5).abs() < 1e-12);
        // A band far thinner than a pixel covers its width over the footprint.
        assert!((band(0.0, 0.01, 1.0) - 0.02).abs() < 1e-12);
    }

    #[test]
    fn fine_detail_fades_with_distance() {
        let near = (0..100)
            .map(|i| fbm(i as f64 * 0.31, 0.5, 4.0, 4, 0.001, 1).abs())
            .sum::<f64>();
        let far = (0..100)
            .map(|i| fbm(i as f64 * 0.31, 0.5, 4.0, 4, 10.0, 1).abs())
            .sum::<f64>();
        assert!(near > 1.0 && far == 0.0);
    }
}
