//! Exact ray intersection with the world's primitives, each in its own local frame.

use nalgebra::{Point3, Vector3};

/// A ray `origin + t * dir`; `dir` need not be unit length, and `t` is in units of `dir`.
#[derive(Debug, Clone, Copy)]
pub struct Ray {
    pub origin: Point3<f64>,
    pub dir: Vector3<f64>,
}

/// A primitive centred on its local origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Axis-aligned box with half extents (metres).
    Box {
        half: Vector3<f64>,
    },
    /// Closed cylinder around the local z axis.
    Cylinder {
        radius: f64,
        half_height: f64,
    },
    Sphere {
        radius: f64,
    },
}

/// Which surface of a shape a ray hit: for boxes the axis (0 x, 1 y, 2 z) of the face normal;
/// for cylinders 0 side, 2 caps; for spheres 0.
pub type Face = u8;

/// A hit in the shape's local frame.
#[derive(Debug, Clone, Copy)]
pub struct LocalHit {
    pub t: f64,
    pub point: Point3<f64>,
    /// Outward unit normal.
    pub normal: Vector3<f64>,
    pub face: Face,
}

impl Shape {
    /// Radius of a sphere around the local origin that holds the shape.
    pub fn bounding_radius(&self) -> f64 {
        match *self {
            Shape::Box { half } => half.norm(),
            Shape::Cylinder {
                radius,
                half_height,
            } => (radius * radius + half_height * half_height).sqrt(),
            Shape::Sphere { radius } => radius,
        }
    }

    /// Nearest hit with `t_min < t < t_max` of a ray from outside the shape.
    pub fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<LocalHit> {
        match *self {
            Shape::Box { half } => intersect_box(ray, &half, t_min, t_max),
            Shape::Cylinder {
                radius,
                half_height,
            } => intersect_cylinder(ray, radius, half_height, t_min, t_max),
            Shape::Sphere { radius } => intersect_sphere(ray, radius, t_min, t_max),
        }
    }
}

/// Slab test; the entry face gives the normal.
fn intersect_box(ray: &Ray, half: &Vector3<f64>, t_min: f64, t_max: f64) -> Option<LocalHit> {
    let mut t0 = t_min;
    let mut t1 = t_max;
    let mut axis = 3usize;
    let mut sign = 0.0;
    for a in 0..3 {
        let (o, d, h) = (ray.origin[a], ray.dir[a], half[a]);
        if d.abs() < 1e-300 {
            if o < -h || o > h {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d;
        let (mut near, mut far) = ((-h - o) * inv, (h - o) * inv);
        let mut s = -1.0;
        if near > far {
            std::mem::swap(&mut near, &mut far);
            s = 1.0;
        }
        if near > t0 {
            t0 = near;
            axis = a;
            sign = s;
        }
        t1 = t1.min(far);
        if t0 > t1 {
            return None;
        }
    }
    if axis == 3 {
        return None; // origin inside the box (or entry before t_min)
    }
    let mut normal = Vector3::zeros();
    normal[axis] = sign;
    Some(LocalHit {
        t: t0,
        point: ray.origin + ray.dir * t0,
        normal,
        face: axis as u8,
    })
}

fn intersect_cylinder(ray: &Ray, r: f64, hh: f64, t_min: f64, t_max: f64) -> Option<LocalHit> {
    let (o, d) = (ray.origin, ray.dir);
    let mut best: Option<LocalHit> = None;
    let mut take = |t: f64, normal: Vector3<f64>, face: Face| {
        if t > t_min && t < t_max && best.is_none_or(|b| t < b.t) {
            best = Some(LocalHit {
                t,
                point: o + d * t,
                normal,
                face,
            });
        }
    };
    // Side: (ox + t dx)^2 + (oy + t dy)^2 = r^2, outer (first) root.
    let a = d.x * d.x + d.y * d.y;
    if a > 1e-300 {
        let b = o.x * d.x + o.y * d.y;
        let c = o.x * o.x + o.y * o.y - r * r;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            let z = o.z + t * d.z;
            if z.abs() <= hh {
                let p = o + d * t;
                take(t, Vector3::new(p.x / r, p.y / r, 0.0), 0);
            }
        }
    }
    // Caps.
    if d.z.abs() > 1e-300 {
        for (zc, nz) in [(hh, 1.0), (-hh, -1.0)] {
            let t = (zc - o.z) / d.z;
            let p = o + d * t;
            if p.x * p.x + p.y * p.y <= r * r && (d.z * nz) < 0.0 {
                take(t, Vector3::new(0.0, 0.0, nz), 2);
            }
        }
    }
    best
}

fn intersect_sphere(ray: &Ray, r: f64, t_min: f64, t_max: f64) -> Option<LocalHit> {
    let (o, d) = (ray.origin.coords, ray.dir);
    let a = d.norm_squared();
    let b = o.dot(&d);
    let c = o.norm_squared() - r * r;
    let disc = b * b - a * c;
    if disc < 0.0 {
        return None;
    }
    let t = (-b - disc.sqrt()) / a;
    if t <= t_min || t >= t_max {
        return None;
    }
    let p = ray.origin + d * t;
    Some(LocalHit {
        t,
        point: p,
        normal: p.coords / r,
        face: 0,
    })
}

/// Whether a ray can come within `radius` of `centre` for some `t` in (0, t_max).
pub fn ray_meets_sphere(ray: &Ray, centre: &Point3<f64>, radius: f64, t_max: f64) -> bool {
    let oc = centre - ray.origin;
    let a = ray.dir.norm_squared();
    let t = (oc.dot(&ray.dir) / a).clamp(0.0, t_max);
    (ray.origin + ray.dir * t - centre).norm_squared() <= radius * radius
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ray(o: [f64; 3], d: [f64; 3]) -> Ray {
        Ray {
            origin: Point3::new(o[0], o[1], o[2]),
            dir: Vector3::new(d[0], d[1], d[2]),
        }
    }

    #[test]
    fn box_hits_near_face_with_outward_normal() {
        let b = Shape::Box {
            half: Vector3::new(1.0, 2.0, 3.0),
        };
        let h = b
            .intersect(&ray([-5.0, 0.5, 0.5], [1.0, 0.0, 0.0]), 0.0, 100.0)
            .unwrap();
        assert!((h.t - 4.0).abs() < 1e-12);
        assert_eq!(h.normal, Vector3::new(-1.0, 0.0, 0.0));
        assert_eq!(h.face, 0);
        assert!(b
            .intersect(&ray([-5.0, 2.5, 0.0], [1.0, 0.0, 0.0]), 0.0, 100.0)
            .is_none());
        assert!(b
            .intersect(&ray([-5.0, 0.0, 0.0], [1.0, 0.0, 0.0]), 0.0, 3.0)
            .is_none());
        // From above at an angle: top face.
        let h = b
            .intersect(&ray([0.0, 0.0, 10.0], [0.1, 0.0, -1.0]), 0.0, 100.0)
            .unwrap();
        assert!((h.t - 7.0).abs() < 1e-12 && h.normal.z == 1.0);
    }

    #[test]
    fn cylinder_side_and_cap() {
        let c = Shape::Cylinder {
            radius: 0.5,
            half_height: 2.0,
        };
        let h = c
            .intersect(&ray([-3.0, 0.0, 0.0], [1.0, 0.0, 0.0]), 0.0, 100.0)
            .unwrap();
        assert!((h.t - 2.5).abs() < 1e-12 && (h.normal.x + 1.0).abs() < 1e-12);
        let h = c
            .intersect(&ray([0.1, 0.0, 5.0], [0.0, 0.0, -1.0]), 0.0, 100.0)
            .unwrap();
        assert!((h.t - 3.0).abs() < 1e-12 && h.face == 2);
        assert!(c
            .intersect(&ray([-3.0, 0.0, 2.5], [1.0, 0.0, 0.0]), 0.0, 100.0)
            .is_none());
    }

    #[test]
    fn sphere_and_bounding_test() {
        let s = Shape::Sphere { radius: 1.0 };
        let h = s
            .intersect(&ray([0.0, 0.0, -4.0], [0.0, 0.0, 2.0]), 0.0, 100.0)
            .unwrap();
        assert!((h.t - 1.5).abs() < 1e-12);
        let r = ray([0.0, 0.0, -4.0], [0.0, 0.0, 1.0]);
        assert!(ray_meets_sphere(
            &r,
            &Point3::new(0.5, 0.0, 0.0),
            1.0,
            100.0
        ));
        assert!(!ray_meets_sphere(
            &r,
            &Point3::new(3.0, 0.0, 0.0),
            1.0,
            100.0
        ));
        assert!(!ray_meets_sphere(
            &r,
            &Point3::new(0.0, 0.0, -10.0),
            1.0,
            100.0
        ));
    }
}
