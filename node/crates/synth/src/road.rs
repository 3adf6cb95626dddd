//! The road's centre line: straight pieces and circular arcs joined with continuous heading.
//! Coordinates are in the world's ground plane (x, y), metres; heading is the angle of the
//! driving direction from +x, counter-clockwise; lateral offsets are positive to the left.

use nalgebra::Vector2;
use std::f64::consts::PI;

/// One piece of centre line.
#[derive(Debug, Clone, Copy)]
pub struct Piece {
    /// Arc length at the start of the piece.
    pub s0: f64,
    pub length: f64,
    pub start: Vector2<f64>,
    pub heading0: f64,
    /// Signed curvature (1/radius, positive turns left); 0 for a straight piece.
    pub curvature: f64,
}

impl Piece {
    fn pose(&self, u: f64) -> (Vector2<f64>, f64) {
        let h = self.heading0 + self.curvature * u;
        if self.curvature == 0.0 {
            (self.start + Vector2::new(h.cos(), h.sin()) * u, h)
        } else {
            let n0 = Vector2::new(-self.heading0.sin(), self.heading0.cos());
            let centre = self.start + n0 / self.curvature;
            (centre - Vector2::new(-h.sin(), h.cos()) / self.curvature, h)
        }
    }

    /// Parameter u in [0, length] of the point of the piece nearest to `p`.
    fn nearest(&self, p: &Vector2<f64>) -> f64 {
        if self.curvature == 0.0 {
            let dir = Vector2::new(self.heading0.cos(), self.heading0.sin());
            return (p - self.start).dot(&dir).clamp(0.0, self.length);
        }
        let k = self.curvature;
        let n0 = Vector2::new(-self.heading0.sin(), self.heading0.cos());
        let centre = self.start + n0 / k;
        let q = p - centre;
        if q.norm() < 1e-9 {
            return 0.0;
        }
        let sk = k.signum();
        let h = (sk * q.x).atan2(-sk * q.y);
        let mut dh = h - self.heading0;
        // The arc sweeps k * u from 0; bring the angle into the sweep's half-turn window.
        dh = (dh * sk + PI).rem_euclid(2.0 * PI) - PI;
        (dh / k.abs()).clamp(0.0, self.length)
    }
}

/// The centre line.
#[derive(Debug, Clone)]
pub struct Road {
    pieces: Vec<Piece>,
}

impl Road {
    /// Builds the centre line from `(length, curvature)` pieces, starting at the origin heading +x.
    pub fn new(parts: &[(f64, f64)]) -> Self {
        let mut pieces = Vec::with_capacity(parts.len());
        let (mut s0, mut start, mut heading) = (0.0, Vector2::zeros(), 0.0);
        for &(length, curvature) in parts {
            let piece = Piece {
                s0,
                length,
                start,
                heading0: heading,
                curvature,
            };
            let (end, h) = piece.pose(length);
            pieces.push(piece);
            s0 += length;
            start = end;
            heading = h;
        }
        Road { pieces }
    }

    pub fn length(&self) -> f64 {
        self.pieces.last().map_or(0.0, |p| p.s0 + p.length)
    }

    pub fn pieces(&self) -> &[Piece] {
        &self.pieces
    }

    /// Position and heading at arc length `s`; beyond either end the line continues straight.
    pub fn pose(&self, s: f64) -> (Vector2<f64>, f64) {
        let (Some(first), Some(last)) = (self.pieces.first(), self.pieces.last()) else {
            return (Vector2::new(s, 0.0), 0.0);
        };
        if s < 0.0 {
            let h = first.heading0;
            return (first.start + Vector2::new(h.cos(), h.sin()) * s, h);
        }
        if s >= last.s0 + last.length {
            let (end, h) = last.pose(last.length);
            return (
                end + Vector2::new(h.cos(), h.sin()) * (s - last.s0 - last.length),
                h,
            );
        }
        let i = self.pieces.partition_point(|p| p.s0 + p.length <= s);
        let p = &self.pieces[i.min(self.pieces.len() - 1)];
        p.pose(s - p.s0)
    }

    /// A point `lateral` metres to the left of the centre line at `s`.
    pub fn point(&self, s: f64, lateral: f64) -> Vector2<f64> {
        let (c, h) = self.pose(s);
        c + Vector2::new(-h.sin(), h.cos()) * lateral
    }

    /// Arc length and lateral offset (left positive) of the nearest centre-line point to `p`.
    pub fn project(&self, p: &Vector2<f64>) -> (f64, f64) {
        let mut best = (0.0, f64::INFINITY, 0.0);
        for piece in &self.pieces {
            let u = piece.nearest(p);
            let (c, h) = piece.pose(u);
            let d = p - c;
            let dist = d.norm_squared();
            if dist < best.1 {
                best = (piece.s0 + u, dist, d.dot(&Vector2::new(-h.sin(), h.cos())));
            }
        }
        (best.0, best.2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arcs_join_smoothly_and_project_back() {
        let road = Road::new(&[
            (50.0, 0.0),
            (40.0, 1.0 / 60.0),
            (30.0, 0.0),
            (35.0, -1.0 / 45.0),
            (20.0, 0.0),
        ]);
        assert!((road.length() - 175.0).abs() < 1e-12);
        let mut prev = road.pose(0.0);
        for i in 1..=1750 {
            let s = i as f64 * 0.1;
            let cur = road.pose(s);
            // Unit speed along the line and continuous heading.
            assert!(((cur.0 - prev.0).norm() - 0.1).abs() < 1e-4, "s={s}");
            assert!((cur.1 - prev.1).abs() < 0.01);
            prev = cur;
        }
        for &(s, lat) in &[
            (10.0, 3.0),
            (60.0, -4.0),
            (70.0, 7.5),
            (120.0, -2.0),
            (140.0, 5.0),
            (170.0, -6.0),
        ] {
            let p = road.point(s, lat);
            let (s2, lat2) = road.project(&p);
            assert!(
                (s2 - s).abs() < 1e-6 && (lat2 - lat).abs() < 1e-6,
                "{s} {lat} -> {s2} {lat2}"
            );
        }
    }
}
