//! The procedural urban world: road, pavements, facades, vehicles, street furniture, a far
//! background and the sky, generated from a seed. World frame: z up, metres; the road starts at
//! the origin heading +x (ROS REP 103: x forward, y left, z up).

use super::geometry::Shape;
use super::road::Road;
use super::texture::Rgb;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector2, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// Road cross-section (metres, lateral offsets from the centre line, left positive).
#[derive(Debug, Clone, Copy)]
pub struct CrossSection {
    pub lane_width: f64,
    /// Driving lanes per direction.
    pub lanes: u32,
    /// Parking strip beside the outer lane on each side.
    pub parking_width: f64,
    pub pavement_width: f64,
    /// Kerb height: pavements are slabs this high.
    pub kerb_height: f64,
}

impl CrossSection {
    /// Half of the carriageway (lanes and parking), i.e. the lateral offset of the kerb.
    pub fn half_width(&self) -> f64 {
        self.lanes as f64 * self.lane_width + self.parking_width
    }

    /// Lateral offset of the centre of lane `i` (0 innermost) of the ego direction (negative: right).
    pub fn lane_centre(&self, i: u32) -> f64 {
        -(i as f64 + 0.5) * self.lane_width
    }
}

/// Surface appearance. Textures are functions of surface coordinates in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Material {
    Facade {
        wall: Rgb,
        window: Rgb,
        period_x: f64,
        period_z: f64,
        seed: u64,
    },
    Roof {
        colour: Rgb,
        seed: u64,
    },
    Concrete {
        colour: Rgb,
        tile: f64,
        seed: u64,
    },
    Paint {
        colour: Rgb,
        seed: u64,
    },
    Glass {
        colour: Rgb,
        seed: u64,
    },
    Bark {
        seed: u64,
    },
    Foliage {
        colour: Rgb,
        seed: u64,
    },
    Metal {
        colour: Rgb,
        seed: u64,
    },
}

/// One primitive of an object, placed in the object's frame.
#[derive(Debug, Clone)]
pub struct Part {
    pub shape: Shape,
    /// Pose of the part in its object's frame.
    pub offset: Isometry3<f64>,
    pub material: Material,
    /// Material of the top face (boxes only), e.g. a roof.
    pub top: Option<Material>,
}

/// How an object moves. Moving objects drive along the road at a fixed lateral offset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Motion {
    Static(Isometry3<f64>),
    /// Constant speed along the road (m/s; negative drives against the road direction).
    Lane {
        s0: f64,
        lateral: f64,
        speed: f64,
    },
    /// Exactly the ego's motion, `gap` metres ahead in the lane at `lateral`: a vehicle that
    /// does not move in the image (the case monodepth2's automask exists for).
    FollowEgo {
        gap: f64,
        lateral: f64,
    },
}

#[derive(Debug, Clone)]
pub struct Object {
    pub parts: Vec<Part>,
    pub motion: Motion,
    /// Radius of a sphere around the object origin that holds all parts.
    pub radius: f64,
}

impl Object {
    fn new(parts: Vec<Part>, motion: Motion) -> Self {
        let radius = parts
            .iter()
            .map(|p| p.offset.translation.vector.norm() + p.shape.bounding_radius())
            .fold(0.0, f64::max);
        Object {
            parts,
            motion,
            radius,
        }
    }

    pub fn is_moving(&self) -> bool {
        !matches!(self.motion, Motion::Static(_))
    }
}

/// Lighting of a scene: a sun, sky light and the sky's colours.
#[derive(Debug, Clone, Copy)]
pub struct Lighting {
    /// Unit vector towards the sun (world frame).
    pub sun: Vector3<f64>,
    pub sun_strength: f64,
    pub ambient: f64,
    pub tint: Rgb,
    pub sky_horizon: Rgb,
    pub sky_zenith: Rgb,
}

/// A far skyline: the inside of a vertical cylinder around `centre`, of height varying with
/// the angle around it.
#[derive(Debug, Clone, Copy)]
pub struct Background {
    pub centre: Vector2<f64>,
    pub radius: f64,
    pub base_height: f64,
    pub height_variation: f64,
    pub seed: u64,
}

/// Side-street openings: a gap in the pavement and facades at arc length `s`, `width` wide,
/// on the left (`side` = 1) or right (-1).
#[derive(Debug, Clone, Copy)]
pub struct SideStreet {
    pub s: f64,
    pub width: f64,
    pub side: f64,
}

/// Everything in a scene.
#[derive(Debug, Clone)]
pub struct World {
    pub seed: u64,
    pub road: Road,
    pub section: CrossSection,
    pub side_streets: Vec<SideStreet>,
    pub objects: Vec<Object>,
    pub lighting: Lighting,
    pub background: Background,
    pub asphalt: Rgb,
    pub ground_seed: u64,
}

fn yaw_pose(p: Vector2<f64>, z: f64, yaw: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(p.x, p.y, z),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}

fn boxed(half: [f64; 3], at: [f64; 3], material: Material) -> Part {
    Part {
        shape: Shape::Box {
            half: Vector3::new(half[0], half[1], half[2]),
        },
        offset: Isometry3::translation(at[0], at[1], at[2]),
        material,
        top: None,
    }
}

fn colour(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> Rgb {
    [
        rng.random_range(lo..hi),
        rng.random_range(lo..hi),
        rng.random_range(lo..hi),
    ]
}

/// A car: body and cabin boxes, origin on the ground under its centre, facing +x.
fn vehicle(rng: &mut ChaCha8Rng) -> Vec<Part> {
    let body = colour(rng, 0.1, 0.9);
    let len = rng.random_range(3.8..4.8);
    let width = rng.random_range(1.7..1.9);
    let seed = rng.random::<u64>();
    let glass = Material::Glass {
        colour: [0.12, 0.14, 0.17],
        seed,
    };
    vec![
        boxed(
            [len / 2.0, width / 2.0, 0.35],
            [0.0, 0.0, 0.65],
            Material::Paint { colour: body, seed },
        ),
        boxed(
            [len / 2.0 - 0.05, width / 2.0 - 0.05, 0.15],
            [0.0, 0.0, 0.15],
            Material::Metal {
                colour: [0.05, 0.05, 0.05],
                seed,
            },
        ),
        Part {
            top: Some(Material::Paint { colour: body, seed }),
            ..boxed(
                [len * 0.26, width / 2.0 - 0.1, 0.3],
                [-0.1 * len, 0.0, 1.3],
                glass,
            )
        },
    ]
}

/// Knobs of scene generation.
#[derive(Debug, Clone, Copy)]
pub struct WorldParams {
    /// Road length to build, metres (the ego drive plus margin).
    pub length: f64,
    /// Probability of a curve after each straight.
    pub curve_probability: f64,
}

impl World {
    /// Generates a scene from `seed`.
    pub fn generate(seed: u64, params: WorldParams) -> World {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let section = CrossSection {
            lane_width: 3.2,
            lanes: 2,
            parking_width: 2.4,
            pavement_width: rng.random_range(2.5..4.0),
            kerb_height: 0.15,
        };
        // Centre line: straights and arcs with turns of 15-80 degrees.
        let mut parts = vec![(rng.random_range(40.0..80.0), 0.0)];
        let mut total = parts[0].0;
        while total < params.length + 60.0 {
            if rng.random_bool(params.curve_probability) {
                let radius = rng.random_range(45.0..140.0);
                let angle = rng.random_range(15.0f64..80.0).to_radians();
                let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                parts.push((radius * angle, sign / radius));
                total += radius * angle;
            }
            let straight = rng.random_range(30.0..100.0);
            parts.push((straight, 0.0));
            total += straight;
        }
        let road = Road::new(&parts);
        let half = section.half_width();
        let mut objects = Vec::new();
        let mut side_streets = Vec::new();
        let mut s = rng.random_range(30.0..80.0);
        while s < road.length() - 20.0 {
            side_streets.push(SideStreet {
                s,
                width: rng.random_range(9.0..14.0),
                side: if rng.random_bool(0.5) { 1.0 } else { -1.0 },
            });
            s += rng.random_range(60.0..140.0);
        }
        let in_street = |s: f64, side: f64, margin: f64| {
            side_streets
                .iter()
                .any(|st| st.side == side && (s - st.s).abs() < st.width / 2.0 + margin)
        };
        let start = -40.0;
        let end = road.length();
        let concrete = Material::Concrete {
            colour: colour(&mut rng, 0.5, 0.7),
            tile: rng.random_range(0.4..0.8),
            seed: rng.random(),
        };
        for side in [-1.0, 1.0] {
            // Pavement slabs (their sides are the kerb).
            let pav_centre = side * (half + section.pavement_width / 2.0);
            let mut s = start;
            while s < end {
                let step = 4.0;
                if !in_street(s + step / 2.0, side, 0.0) {
                    let (c, h) = road.pose(s + step / 2.0);
                    let p = c + Vector2::new(-h.sin(), h.cos()) * pav_centre;
                    let slab = Part {
                        shape: Shape::Box {
                            half: Vector3::new(
                                step / 2.0 + 0.02,
                                section.pavement_width / 2.0,
                                section.kerb_height / 2.0,
                            ),
                        },
                        offset: Isometry3::identity(),
                        material: concrete,
                        top: None,
                    };
                    objects.push(Object::new(
                        vec![slab],
                        Motion::Static(yaw_pose(p, section.kerb_height / 2.0, h)),
                    ));
                }
                s += step;
            }
            // Facades with gaps.
            let mut s = start;
            while s < end {
                let length = rng.random_range(8.0..24.0);
                let gap = if rng.random_bool(0.2) {
                    rng.random_range(4.0..12.0)
                } else {
                    rng.random_range(0.0..1.5)
                };
                let centre_s = s + length / 2.0;
                if !in_street(centre_s, side, length / 2.0 + 1.0) {
                    let depth = rng.random_range(8.0..16.0);
                    let height = rng.random_range(6.0..32.0);
                    let setback = rng.random_range(0.0..2.5);
                    let lateral = side * (half + section.pavement_width + setback + depth / 2.0);
                    let (c, h) = road.pose(centre_s);
                    let p = c + Vector2::new(-h.sin(), h.cos()) * lateral;
                    let facade = Material::Facade {
                        wall: colour(&mut rng, 0.3, 0.85),
                        window: colour(&mut rng, 0.05, 0.3),
                        period_x: rng.random_range(2.5..4.5),
                        period_z: rng.random_range(2.8..3.6),
                        seed: rng.random(),
                    };
                    let roof = Material::Roof {
                        colour: colour(&mut rng, 0.15, 0.35),
                        seed: rng.random(),
                    };
                    let part = Part {
                        top: Some(roof),
                        ..boxed(
                            [length / 2.0, depth / 2.0, height / 2.0],
                            [0.0, 0.0, height / 2.0],
                            facade,
                        )
                    };
                    objects.push(Object::new(vec![part], Motion::Static(yaw_pose(p, 0.0, h))));
                }
                s += length + gap;
            }
            // Poles and trees on the pavement.
            let mut s = start + rng.random_range(0.0..20.0);
            while s < end {
                if !in_street(s, side, 1.0) {
                    let (c, h) = road.pose(s);
                    let n = Vector2::new(-h.sin(), h.cos());
                    if rng.random_bool(0.5) {
                        let p = c + n * side * (half + 0.5);
                        let metal = Material::Metal {
                            colour: colour(&mut rng, 0.3, 0.5),
                            seed: rng.random(),
                        };
                        let pole = Part {
                            shape: Shape::Cylinder {
                                radius: 0.09,
                                half_height: 3.2,
                            },
                            offset: Isometry3::translation(0.0, 0.0, 3.2),
                            material: metal,
                            top: None,
                        };
                        let lamp = boxed([0.6, 0.15, 0.08], [-0.4 * side, 0.0, 6.3], metal);
                        objects.push(Object::new(
                            vec![pole, lamp],
                            Motion::Static(yaw_pose(p, 0.0, h + PI / 2.0)),
                        ));
                    } else {
                        let p = c + n
                            * side
                            * (half + section.pavement_width * rng.random_range(0.4..0.7));
                        let trunk_h = rng.random_range(2.0..3.2);
                        let crown = rng.random_range(1.3..2.4);
                        let trunk = Part {
                            shape: Shape::Cylinder {
                                radius: 0.14,
                                half_height: trunk_h / 2.0,
                            },
                            offset: Isometry3::translation(0.0, 0.0, trunk_h / 2.0),
                            material: Material::Bark { seed: rng.random() },
                            top: None,
                        };
                        let leaves = Part {
                            shape: Shape::Sphere { radius: crown },
                            offset: Isometry3::translation(0.0, 0.0, trunk_h + crown * 0.8),
                            material: Material::Foliage {
                                colour: [
                                    rng.random_range(0.1..0.3),
                                    rng.random_range(0.3..0.55),
                                    rng.random_range(0.05..0.2),
                                ],
                                seed: rng.random(),
                            },
                            top: None,
                        };
                        objects.push(Object::new(
                            vec![trunk, leaves],
                            Motion::Static(yaw_pose(p, 0.0, 0.0)),
                        ));
                    }
                }
                s += rng.random_range(12.0..30.0);
            }
            // Parked vehicles in the parking strip.
            let mut s = start + rng.random_range(0.0..15.0);
            while s < end {
                if !in_street(s, side, 3.0) && rng.random_bool(0.55) {
                    let (c, h) = road.pose(s);
                    let lateral = side * (half - section.parking_width / 2.0);
                    let p = c + Vector2::new(-h.sin(), h.cos()) * lateral;
                    let yaw = h + if side > 0.0 { PI } else { 0.0 } + rng.random_range(-0.05..0.05);
                    objects.push(Object::new(
                        vehicle(&mut rng),
                        Motion::Static(yaw_pose(p, 0.0, yaw)),
                    ));
                }
                s += rng.random_range(5.5..9.0);
            }
        }
        // Moving traffic: each lane has one speed, so vehicles never run into each other.
        for (lateral, direction) in [
            (section.lane_centre(1), 1.0),
            (-section.lane_centre(0), -1.0),
            (-section.lane_centre(1), -1.0),
        ] {
            let speed = direction * rng.random_range(4.0..14.0);
            let mut s = start + rng.random_range(0.0..30.0);
            while s < end + 100.0 {
                let motion = Motion::Lane {
                    s0: s,
                    lateral,
                    speed,
                };
                objects.push(Object::new(vehicle(&mut rng), motion));
                s += rng.random_range(18.0..60.0);
            }
        }
        // A vehicle ahead in the ego lane at exactly the ego's speed.
        if rng.random_bool(0.8) {
            let gap = rng.random_range(12.0..30.0);
            objects.push(Object::new(
                vehicle(&mut rng),
                Motion::FollowEgo {
                    gap,
                    lateral: section.lane_centre(0),
                },
            ));
        }
        let elevation = rng.random_range(20.0f64..60.0).to_radians();
        let azimuth = rng.random_range(0.0..2.0 * PI);
        let lighting = Lighting {
            sun: Vector3::new(
                elevation.cos() * azimuth.cos(),
                elevation.cos() * azimuth.sin(),
                elevation.sin(),
            ),
            sun_strength: rng.random_range(0.55..0.85),
            ambient: rng.random_range(0.3..0.5),
            tint: [
                rng.random_range(0.95..1.05),
                1.0,
                rng.random_range(0.9..1.05),
            ],
            sky_horizon: [
                rng.random_range(0.7..0.85),
                rng.random_range(0.78..0.9),
                rng.random_range(0.85..0.95),
            ],
            sky_zenith: [
                rng.random_range(0.25..0.4),
                rng.random_range(0.4..0.55),
                rng.random_range(0.75..0.9),
            ],
        };
        let (mid, _) = road.pose(road.length() / 2.0);
        let background = Background {
            centre: mid,
            radius: 1500.0 + road.length(),
            base_height: rng.random_range(30.0..80.0),
            height_variation: rng.random_range(40.0..150.0),
            seed: rng.random(),
        };
        World {
            seed,
            road,
            section,
            side_streets,
            objects,
            lighting,
            background,
            asphalt: {
                let g = rng.random_range(0.22..0.34);
                [g, g, g * 1.03]
            },
            ground_seed: rng.random(),
        }
    }

    /// A straight road with nothing on it, flat grey asphalt and fixed lighting: the starting
    /// point for scenes with known geometry.
    pub fn empty() -> World {
        World {
            seed: 0,
            road: Road::new(&[(1000.0, 0.0)]),
            section: CrossSection {
                lane_width: 3.2,
                lanes: 2,
                parking_width: 2.4,
                pavement_width: 3.0,
                kerb_height: 0.15,
            },
            side_streets: Vec::new(),
            objects: Vec::new(),
            lighting: Lighting {
                sun: Vector3::new(0.3, 0.2, 0.9).normalize(),
                sun_strength: 0.7,
                ambient: 0.4,
                tint: [1.0; 3],
                sky_horizon: [0.8, 0.85, 0.9],
                sky_zenith: [0.3, 0.45, 0.8],
            },
            background: Background {
                centre: Vector2::new(500.0, 0.0),
                radius: 3000.0,
                base_height: 50.0,
                height_variation: 50.0,
                seed: 0,
            },
            asphalt: [0.3, 0.3, 0.3],
            ground_seed: 0,
        }
    }

    /// The same scene with its traffic stopped: every vehicle in a lane stays at its pose at
    /// time 0, and the one following the ego in its lane (which would stand in its way) is
    /// removed.
    pub fn without_traffic(mut self) -> World {
        let objects = std::mem::take(&mut self.objects);
        self.objects = objects
            .into_iter()
            .filter(|o| !matches!(o.motion, Motion::FollowEgo { .. }))
            .map(|o| Object {
                motion: Motion::Static(self.pose_of(&o, 0.0, 0.0)),
                ..o
            })
            .collect();
        self
    }

    /// Adds a static object made of `parts` at `pose` (`T_world_object`).
    pub fn add_static(&mut self, parts: Vec<Part>, pose: Isometry3<f64>) {
        self.objects.push(Object::new(parts, Motion::Static(pose)));
    }

    /// Pose of object `i` at `time` (seconds from the start of the drive), given the ego's arc
    /// length at that time.
    pub fn object_pose(&self, i: usize, time: f64, ego_s: f64) -> Isometry3<f64> {
        self.pose_of(&self.objects[i], time, ego_s)
    }

    fn pose_of(&self, object: &Object, time: f64, ego_s: f64) -> Isometry3<f64> {
        match object.motion {
            Motion::Static(pose) => pose,
            Motion::Lane { s0, lateral, speed } => {
                let s = s0 + speed * time;
                let (c, h) = self.road.pose(s);
                let p = c + Vector2::new(-h.sin(), h.cos()) * lateral;
                yaw_pose(p, 0.0, h + if speed < 0.0 { PI } else { 0.0 })
            }
            Motion::FollowEgo { gap, lateral } => {
                let (c, h) = self.road.pose(ego_s + gap);
                yaw_pose(c + Vector2::new(-h.sin(), h.cos()) * lateral, 0.0, h)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_world_without_traffic_keeps_every_vehicle_where_it_starts_but_the_one_ahead() {
        let params = WorldParams {
            length: 300.0,
            curve_probability: 0.6,
        };
        // A scene with moving traffic and a vehicle following the ego.
        let world = (0..50)
            .map(|seed| World::generate(seed, params))
            .find(|w| {
                w.objects
                    .iter()
                    .any(|o| matches!(o.motion, Motion::Lane { .. }))
                    && w.objects
                        .iter()
                        .any(|o| matches!(o.motion, Motion::FollowEgo { .. }))
            })
            .expect("a scene with traffic");
        let kept: Vec<Isometry3<f64>> = (0..world.objects.len())
            .filter(|&i| !matches!(world.objects[i].motion, Motion::FollowEgo { .. }))
            .map(|i| world.object_pose(i, 0.0, 0.0))
            .collect();
        let still = world.clone().without_traffic();
        assert_eq!(still.objects.len(), kept.len());
        assert!(still.objects.iter().all(|o| !o.is_moving()));
        for (i, start) in kept.iter().enumerate() {
            for (time, ego_s) in [(0.0, 0.0), (5.0, 40.0)] {
                let d = (still.object_pose(i, time, ego_s).to_homogeneous()
                    - start.to_homogeneous())
                .abs()
                .max();
                assert!(d < 1e-12, "object {i} at {time} s moved by {d}");
            }
        }
    }
}
