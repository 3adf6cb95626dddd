//! Exact ray casting of a [`World`] from the ego camera: RGB, depth along the optical axis,
//! and dense forward optical flow with an occlusion mask.

use super::ego::EgoDrive;
use super::geometry::{ray_meets_sphere, Ray, Shape};
use super::texture::{band, fbm, grid_cell, mix, scale, value_noise, Rgb};
use super::world::{Material, World};
use nalgebra::{Isometry3, Point3, Vector2, Vector3};
use rayon::prelude::*;

/// Pinhole intrinsics, pixels. Pixel (u, v) covers [u, u+1) x [v, v+1); its centre is (u+0.5, v+0.5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Camera {
    /// KITTI's horizontal field of view (fx = 0.58 width, about 81 degrees), square pixels,
    /// principal point at the image centre.
    pub fn kitti_like(width: u32, height: u32) -> Self {
        let f = 0.58 * width as f64;
        Camera {
            width,
            height,
            fx: f,
            fy: f,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
        }
    }

    /// Direction of the ray through image point (u, v) in the optical frame, with z = 1.
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// Image point of a camera-frame point (z > 0).
    pub fn project(&self, p: &Point3<f64>) -> (f64, f64) {
        (self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy)
    }

    fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// What a pixel sees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HitKind {
    Sky,
    Ground,
    Background,
    Object { object: u32, part: u16, face: u8 },
}

/// A surface point seen by a pixel, in coordinates that move with its surface: the object
/// frame for objects, the world frame for the ground and background, the world direction for
/// the sky.
#[derive(Debug, Clone, Copy)]
pub struct SurfaceHit {
    pub kind: HitKind,
    pub local: Point3<f64>,
}

/// One rendered frame.
#[derive(Debug, Clone)]
pub struct RenderedFrame {
    pub time: f64,
    /// `T_world_camera` of the frame.
    pub camera_pose: Isometry3<f64>,
    /// Tightly packed rgb8.
    pub rgb: Vec<u8>,
    /// Metres along the optical axis; +inf for the sky (REP 118: too far to measure).
    pub depth: Vec<f32>,
    pub hits: Vec<SurfaceHit>,
}

/// Forward flow of frame t-1 into frame t, on frame t-1's pixel grid.
#[derive(Debug, Clone)]
pub struct Flow {
    /// (du, dv) per pixel, pixels: pixel p of frame t-1 is at p + flow(p) in frame t.
    pub flow: Vec<f32>,
    /// 255 where the surface point is not visible in frame t (occluded or outside the image), else 0.
    pub occluded: Vec<u8>,
}

struct PartState {
    world_from_part: Isometry3<f64>,
    part_from_world: Isometry3<f64>,
    object: u32,
    part: u16,
}

struct ObjectState {
    centre: Point3<f64>,
    radius: f64,
    parts: std::ops::Range<usize>,
}

const TILE: u32 = 16;
/// Objects farther than this from the camera are not drawn (the background covers the view).
const MAX_RANGE: f64 = 300.0;

/// The world at one instant, prepared for casting rays from one camera pose.
pub struct Snapshot {
    pub time: f64,
    pub camera_pose: Isometry3<f64>,
    object_poses: Vec<Isometry3<f64>>,
    parts: Vec<PartState>,
    objects: Vec<ObjectState>,
    /// Per image tile, the indices into `objects` whose bounding sphere may cover it.
    tiles: Vec<Vec<u32>>,
    tiles_x: u32,
}

struct Hit {
    t: f64,
    kind: HitKind,
    normal: Vector3<f64>,
    /// Point in the part's frame (objects) or world (ground, background).
    part_point: Point3<f64>,
    world_point: Point3<f64>,
}

/// A world, an ego drive and a camera: everything needed to render a sequence.
pub struct Scene<'a> {
    pub world: &'a World,
    pub ego: &'a EgoDrive,
    pub camera: Camera,
}

impl<'a> Scene<'a> {
    /// Poses of everything at `time` and per-tile candidate lists for the camera.
    pub fn snapshot(&self, time: f64) -> Snapshot {
        let camera_pose = self.ego.camera_pose(&self.world.road, time);
        let camera_from_world = camera_pose.inverse();
        let ego_s = self.ego.s(time);
        let object_poses: Vec<Isometry3<f64>> = (0..self.world.objects.len())
            .map(|i| self.world.object_pose(i, time, ego_s))
            .collect();
        let mut parts = Vec::new();
        let mut objects = Vec::new();
        let cam = self.camera;
        let tiles_x = cam.width.div_ceil(TILE);
        let tiles_y = cam.height.div_ceil(TILE);
        let mut tiles = vec![Vec::new(); (tiles_x * tiles_y) as usize];
        for (i, (obj, pose)) in self.world.objects.iter().zip(&object_poses).enumerate() {
            let centre = Point3::from(pose.translation.vector);
            let c = camera_from_world * centre;
            let r = obj.radius;
            if c.z < -r || c.coords.norm() > MAX_RANGE + r {
                continue;
            }
            let start = parts.len();
            for (j, part) in obj.parts.iter().enumerate() {
                let world_from_part = pose * part.offset;
                parts.push(PartState {
                    world_from_part,
                    part_from_world: world_from_part.inverse(),
                    object: i as u32,
                    part: j as u16,
                });
            }
            let index = objects.len() as u32;
            objects.push(ObjectState {
                centre,
                radius: r,
                parts: start..parts.len(),
            });
            // Conservative screen rectangle of the bounding sphere.
            let (x0, x1, y0, y1) = if c.z - r > 0.05 {
                let zn = c.z - r;
                let ex = r * cam.fx / zn + 1.0;
                let ey = r * cam.fy / zn + 1.0;
                let (u0, u1) = (
                    (cam.fx * c.x / c.z).min(cam.fx * c.x / zn),
                    (cam.fx * c.x / c.z).max(cam.fx * c.x / zn),
                );
                let (v0, v1) = (
                    (cam.fy * c.y / c.z).min(cam.fy * c.y / zn),
                    (cam.fy * c.y / c.z).max(cam.fy * c.y / zn),
                );
                (
                    u0 + cam.cx - ex,
                    u1 + cam.cx + ex,
                    v0 + cam.cy - ey,
                    v1 + cam.cy + ey,
                )
            } else {
                (
                    f64::NEG_INFINITY,
                    f64::INFINITY,
                    f64::NEG_INFINITY,
                    f64::INFINITY,
                )
            };
            let tx0 = (x0 / TILE as f64).floor().max(0.0) as u32;
            let ty0 = (y0 / TILE as f64).floor().max(0.0) as u32;
            let tx1 = ((x1 / TILE as f64).floor().min(tiles_x as f64 - 1.0)).max(-1.0);
            let ty1 = ((y1 / TILE as f64).floor().min(tiles_y as f64 - 1.0)).max(-1.0);
            if tx1 < 0.0 || ty1 < 0.0 {
                continue;
            }
            for ty in ty0..=ty1 as u32 {
                for tx in tx0..=tx1 as u32 {
                    tiles[(ty * tiles_x + tx) as usize].push(index);
                }
            }
        }
        Snapshot {
            time,
            camera_pose,
            object_poses,
            parts,
            objects,
            tiles,
            tiles_x,
        }
    }

    /// World-frame ray through image point (u, v) of the snapshot's camera; `t` is depth.
    fn ray(&self, snap: &Snapshot, u: f64, v: f64) -> Ray {
        let d = self.camera.ray(u, v);
        Ray {
            origin: Point3::from(snap.camera_pose.translation.vector),
            dir: snap.camera_pose.rotation * d,
        }
    }

    fn cast(&self, snap: &Snapshot, u: f64, v: f64) -> Hit {
        let ray = self.ray(snap, u, v);
        let mut best = Hit {
            t: f64::INFINITY,
            kind: HitKind::Sky,
            normal: Vector3::zeros(),
            part_point: Point3::origin(),
            world_point: Point3::origin(),
        };
        // Ground plane z = 0.
        if ray.dir.z < 0.0 {
            let t = -ray.origin.z / ray.dir.z;
            let p = ray.origin + ray.dir * t;
            best = Hit {
                t,
                kind: HitKind::Ground,
                normal: Vector3::z(),
                part_point: p,
                world_point: p,
            };
        }
        let tx = ((u / TILE as f64).floor().max(0.0) as u32).min(snap.tiles_x - 1);
        let ty =
            ((v / TILE as f64).floor().max(0.0) as u32).min(self.camera.height.div_ceil(TILE) - 1);
        for &oi in &snap.tiles[(ty * snap.tiles_x + tx) as usize] {
            let o = &snap.objects[oi as usize];
            if !ray_meets_sphere(&ray, &o.centre, o.radius, best.t) {
                continue;
            }
            for ps in &snap.parts[o.parts.clone()] {
                let local = Ray {
                    origin: ps.part_from_world * ray.origin,
                    dir: ps.part_from_world.rotation * ray.dir,
                };
                let part = &self.world.objects[ps.object as usize].parts[ps.part as usize];
                if let Some(h) = part.shape.intersect(&local, 1e-6, best.t) {
                    best = Hit {
                        t: h.t,
                        kind: HitKind::Object {
                            object: ps.object,
                            part: ps.part,
                            face: h.face,
                        },
                        normal: ps.world_from_part.rotation * h.normal,
                        part_point: h.point,
                        world_point: ray.origin + ray.dir * h.t,
                    };
                }
            }
        }
        if best.t.is_infinite() {
            if let Some((t, p)) = self.background_hit(&ray) {
                let n = Vector3::new(
                    self.world.background.centre.x - p.x,
                    self.world.background.centre.y - p.y,
                    0.0,
                )
                .normalize();
                best = Hit {
                    t,
                    kind: HitKind::Background,
                    normal: n,
                    part_point: p,
                    world_point: p,
                };
            }
        }
        best
    }

    fn background_height(&self, p: &Point3<f64>) -> f64 {
        let b = &self.world.background;
        let angle = (p.y - b.centre.y).atan2(p.x - b.centre.x);
        let x = angle * 40.0;
        b.base_height
            + b.height_variation
                * (value_noise(x, 0.5, b.seed) * 0.7 + value_noise(x * 4.0, 1.5, b.seed) * 0.3)
    }

    fn background_hit(&self, ray: &Ray) -> Option<(f64, Point3<f64>)> {
        let b = &self.world.background;
        let o = Vector2::new(ray.origin.x - b.centre.x, ray.origin.y - b.centre.y);
        let d = Vector2::new(ray.dir.x, ray.dir.y);
        let a = d.norm_squared();
        if a < 1e-12 {
            return None;
        }
        let bb = o.dot(&d);
        let c = o.norm_squared() - b.radius * b.radius;
        let t = (-bb + (bb * bb - a * c).max(0.0).sqrt()) / a;
        let p = ray.origin + ray.dir * t;
        (t > 0.0 && p.z >= 0.0 && p.z <= self.background_height(&p)).then_some((t, p))
    }

    fn sky(&self, dir: &Vector3<f64>) -> Rgb {
        let l = &self.world.lighting;
        let d = dir.normalize();
        let e = d.z.max(0.0).sqrt();
        let sun = d.dot(&l.sun).max(0.0).powi(64) * 0.4;
        let c = mix(l.sky_horizon, l.sky_zenith, e);
        [c[0] + sun, c[1] + sun, c[2] + sun * 0.8]
    }

    fn albedo(&self, hit: &Hit, footprint: f64) -> Rgb {
        let w = self.world;
        match hit.kind {
            HitKind::Sky => [0.0; 3],
            HitKind::Ground => self.ground(&hit.world_point, footprint),
            HitKind::Background => {
                let p = &hit.world_point;
                let angle = (p.y - w.background.centre.y).atan2(p.x - w.background.centre.x)
                    * w.background.radius;
                let n = fbm(angle, p.z, 0.05, 4, footprint, w.background.seed);
                mix([0.35, 0.4, 0.42], w.lighting.sky_horizon, 0.35 + 0.3 * n)
            }
            HitKind::Object { object, part, face } => {
                let part = &w.objects[object as usize].parts[part as usize];
                let material = if face == 2 && hit.normal.z > 0.5 {
                    part.top.unwrap_or(part.material)
                } else {
                    part.material
                };
                surface(material, &part.shape, &hit.part_point, face, footprint)
            }
        }
    }

    fn ground(&self, p: &Point3<f64>, footprint: f64) -> Rgb {
        let w = self.world;
        let sec = &w.section;
        let (s, lat) = w.road.project(&Vector2::new(p.x, p.y));
        let noise = fbm(p.x, p.y, 1.5, 7, footprint, w.ground_seed);
        let half = sec.half_width();
        let in_street = w
            .side_streets
            .iter()
            .any(|st| (s - st.s).abs() < st.width / 2.0 && lat * st.side > 0.0);
        if lat.abs() <= half || in_street {
            let mut c = scale(w.asphalt, 1.0 + 0.45 * noise);
            if lat.abs() <= half {
                let white = [0.85, 0.85, 0.82];
                let lw = sec.lane_width;
                let mut paint =
                    band(lat - 0.15, 0.06, footprint).max(band(lat + 0.15, 0.06, footprint));
                for k in 1..sec.lanes {
                    let dash = grid_cell(s, 9.0, 0.35, footprint);
                    paint = paint.max(dash * band(lat.abs() - k as f64 * lw, 0.07, footprint));
                }
                paint = paint.max(band(lat.abs() - sec.lanes as f64 * lw, 0.08, footprint));
                c = mix(c, scale(white, 1.0 + 0.1 * noise), paint);
            }
            c
        } else {
            // Beyond the pavements: a concrete plaza with coarse slabs.
            let slab = grid_cell(p.x, 2.0, 0.96, footprint) * grid_cell(p.y, 2.0, 0.96, footprint);
            scale(
                [0.5, 0.48, 0.44],
                (0.75 + 0.25 * slab) * (1.0 + 0.35 * noise),
            )
        }
    }

    fn shade(&self, hit: &Hit, view: &Vector3<f64>) -> Rgb {
        if let HitKind::Sky = hit.kind {
            return self.sky(view);
        }
        let l = &self.world.lighting;
        let cos = (hit.normal.dot(view) / view.norm()).abs().max(0.1);
        let footprint = hit.t / self.camera.fx / cos;
        let a = self.albedo(hit, footprint);
        let light = l.ambient + l.sun_strength * hit.normal.dot(&l.sun).max(0.0);
        [
            a[0] * light * l.tint[0],
            a[1] * light * l.tint[1],
            a[2] * light * l.tint[2],
        ]
    }

    /// Surface point of a hit in coordinates that move with its surface.
    fn surface_point(&self, snap: &Snapshot, hit: &Hit, dir: &Vector3<f64>) -> SurfaceHit {
        let local = match hit.kind {
            HitKind::Sky => Point3::from(dir.normalize()),
            HitKind::Ground | HitKind::Background => hit.world_point,
            HitKind::Object { object, .. } => {
                snap.object_poses[object as usize].inverse_transform_point(&hit.world_point)
            }
        };
        SurfaceHit {
            kind: hit.kind,
            local,
        }
    }

    /// Renders the snapshot's camera view.
    pub fn render(&self, snap: &Snapshot) -> RenderedFrame {
        let cam = self.camera;
        let mut rgb = vec![0u8; cam.pixels() * 3];
        let mut depth = vec![0f32; cam.pixels()];
        let mut hits = vec![
            SurfaceHit {
                kind: HitKind::Sky,
                local: Point3::origin()
            };
            cam.pixels()
        ];
        let w = cam.width as usize;
        rgb.par_chunks_mut(w * 3)
            .zip(depth.par_chunks_mut(w))
            .zip(hits.par_chunks_mut(w))
            .enumerate()
            .for_each(|(v, ((rgb_row, depth_row), hit_row))| {
                for u in 0..w {
                    let (uf, vf) = (u as f64 + 0.5, v as f64 + 0.5);
                    let hit = self.cast(snap, uf, vf);
                    let dir = snap.camera_pose.rotation * cam.ray(uf, vf);
                    let c = self.shade(&hit, &dir);
                    for k in 0..3 {
                        rgb_row[u * 3 + k] = (c[k].clamp(0.0, 1.0) * 255.0).round() as u8;
                    }
                    depth_row[u] = hit.t as f32;
                    hit_row[u] = self.surface_point(snap, &hit, &dir);
                }
            });
        RenderedFrame {
            time: snap.time,
            camera_pose: snap.camera_pose,
            rgb,
            depth,
            hits,
        }
    }

    /// Where the surface point `hit` (seen at `prev`'s time) is at `snap`'s time, in `snap`'s
    /// camera frame; for the sky, a direction.
    fn moved(&self, snap: &Snapshot, hit: &SurfaceHit) -> Point3<f64> {
        let camera_from_world = snap.camera_pose.inverse();
        match hit.kind {
            HitKind::Sky => Point3::from(camera_from_world.rotation * hit.local.coords),
            HitKind::Ground | HitKind::Background => camera_from_world * hit.local,
            HitKind::Object { object, .. } => {
                camera_from_world * (snap.object_poses[object as usize] * hit.local)
            }
        }
    }

    /// Forward flow from `prev` (frame t-1) to the snapshot's time (frame t), with occlusion.
    pub fn flow(&self, prev: &RenderedFrame, snap: &Snapshot) -> Flow {
        let cam = self.camera;
        let w = cam.width as usize;
        let mut flow = vec![0f32; cam.pixels() * 2];
        let mut occluded = vec![0u8; cam.pixels()];
        flow.par_chunks_mut(w * 2)
            .zip(occluded.par_chunks_mut(w))
            .enumerate()
            .for_each(|(v, (flow_row, occ_row))| {
                for u in 0..w {
                    let hit = &prev.hits[v * w + u];
                    let q = self.moved(snap, hit);
                    let (uf, vf) = (u as f64 + 0.5, v as f64 + 0.5);
                    if q.z <= 1e-6 {
                        // Behind the camera now: no meaningful image position.
                        occ_row[u] = 255;
                        continue;
                    }
                    let (u2, v2) = cam.project(&q);
                    flow_row[2 * u] = (u2 - uf) as f32;
                    flow_row[2 * u + 1] = (v2 - vf) as f32;
                    let inside =
                        u2 >= 0.0 && v2 >= 0.0 && u2 < cam.width as f64 && v2 < cam.height as f64;
                    let visible = inside && {
                        let seen = self.cast(snap, u2, v2);
                        match hit.kind {
                            HitKind::Sky => seen.kind == HitKind::Sky,
                            _ => (seen.t - q.z).abs() <= 1e-6 * q.z.max(1.0) + 1e-4,
                        }
                    };
                    occ_row[u] = if visible { 0 } else { 255 };
                }
            });
        Flow { flow, occluded }
    }

    /// Whether a pixel's surface moves in the world (a moving vehicle).
    pub fn is_moving(&self, hit: &SurfaceHit) -> bool {
        matches!(hit.kind, HitKind::Object { object, .. } if self.world.objects[object as usize].is_moving())
    }
}

/// Albedo of an object's surface at a part-local point.
fn surface(material: Material, shape: &Shape, p: &Point3<f64>, face: u8, footprint: f64) -> Rgb {
    // Two surface coordinates in metres: horizontal along the face, and height.
    let (a, b) = match (*shape, face) {
        (Shape::Box { half }, 0) => (p.y, p.z + half.z),
        (Shape::Box { half }, 1) => (p.x, p.z + half.z),
        (Shape::Box { .. }, _) => (p.x, p.y),
        (
            Shape::Cylinder {
                radius,
                half_height,
            },
            0,
        ) => (p.y.atan2(p.x) * radius, p.z + half_height),
        (Shape::Cylinder { .. }, _) => (p.x, p.y),
        (Shape::Sphere { radius }, _) => (p.y.atan2(p.x) * radius, p.z),
    };
    match material {
        Material::Facade {
            wall,
            window,
            period_x,
            period_z,
            seed,
        } => {
            if face == 2 {
                return scale(wall, 0.6);
            }
            let n = fbm(a, b, 1.2, 6, footprint, seed);
            let brick = grid_cell(b, 0.3, 0.85, footprint) * 0.1 + 0.9;
            let wall_c = scale(wall, (1.0 + 0.35 * n) * brick);
            let win = grid_cell(a, period_x, 0.5, footprint)
                * grid_cell(b - 0.8, period_z, 0.5, footprint);
            let glass = scale(window, 1.0 + 0.8 * fbm(a, b, 0.7, 3, footprint, seed ^ 1));
            mix(wall_c, glass, win)
        }
        Material::Roof { colour, seed } => {
            scale(colour, 1.0 + 0.4 * fbm(a, b, 1.0, 6, footprint, seed))
        }
        Material::Concrete { colour, tile, seed } => {
            let grout = grid_cell(a, tile, 0.92, footprint) * grid_cell(b, tile, 0.92, footprint);
            scale(
                colour,
                (0.7 + 0.3 * grout) * (1.0 + 0.3 * fbm(a, b, 3.0, 5, footprint, seed)),
            )
        }
        Material::Paint { colour, seed } => {
            scale(colour, 1.0 + 0.15 * fbm(a, b, 2.0, 5, footprint, seed))
        }
        Material::Glass { colour, seed } => {
            scale(colour, 1.0 + 0.6 * fbm(a, b, 1.5, 4, footprint, seed))
        }
        Material::Bark { seed } => scale(
            [0.3, 0.22, 0.15],
            1.0 + 0.5 * fbm(a * 3.0, b, 2.0, 5, footprint, seed),
        ),
        Material::Foliage { colour, seed } => {
            scale(colour, 1.0 + 0.7 * fbm(a, b, 2.5, 6, footprint, seed))
        }
        Material::Metal { colour, seed } => {
            scale(colour, 1.0 + 0.25 * fbm(a, b, 2.0, 4, footprint, seed))
        }
    }
}
