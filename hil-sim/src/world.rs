//! The simulated world and its ground truth: workers walking routes or random walks,
//! machines driving while their engine runs, static equipment with hot spots, all standing
//! on the terrain (the scenario's plane, pads and trenches rasterised by [`terrain_of`]).
//! Every state is a pure function of the scenario, its seed and the simulated time, so
//! frames rendered in any order, on any thread, agree with the truth used for scoring.

use std::sync::Arc;

use crate::scenario::{DressMode, Scenario, TerrainSpec, WorkerSpec};
use geometry::nalgebra::{Vector2, Vector3};
use geometry::terrain::{HeightGrid, Plane, Terrain, TerrainError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// What an actor is, for rendering, detection and scoring.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActorKind {
    /// A person on foot (detected and tracked as `worker`).
    Worker,
    /// A vehicle (detected and tracked by its kind, its engine time counts for CO2).
    Machine,
    /// Static equipment (inventory; may carry a heat source).
    Equipment,
}

/// Solid shape of an actor, standing on the ground at its position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Vertical cylinder.
    Cylinder { radius_m: f64, height_m: f64 },
    /// Box `[length along heading, width, height]`.
    Cuboid { size_m: [f64; 3] },
}

impl Shape {
    /// Height of the shape, metres.
    pub fn height_m(&self) -> f64 {
        match self {
            Shape::Cylinder { height_m, .. } => *height_m,
            Shape::Cuboid { size_m } => size_m[2],
        }
    }
}

/// A sphere in the site frame (a heat source).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    pub center_in_site: Vector3<f64>,
    pub radius_m: f64,
    pub temperature_c: f64,
}

/// One actor at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct ActorState {
    /// Stable truth id (index in the world).
    pub id: u32,
    pub kind: ActorKind,
    /// Site class name (`worker`, `excavator`, `transformer`, …).
    pub class: String,
    /// Centre of the footprint on the ground (z = terrain height there), site frame, metres.
    pub position_in_site: Vector3<f64>,
    /// Heading about z, radians (0 = +x).
    pub yaw_rad: f64,
    pub velocity_m_s: Vector2<f64>,
    pub shape: Shape,
    /// Body surface temperature, °C.
    pub body_c: f64,
    /// Engine running (machines only).
    pub engine_on: bool,
    /// Engine-bay temperature now, °C (machines only).
    pub engine_c: f64,
    /// RGB albedo of the body, 0–255: a worker's vest, a machine's livery.
    pub color: [u8; 3],
    /// A worker's helmet and trousers (machines and equipment: [`Dress::default`], unused).
    pub dress: Dress,
    /// A hot sphere on the actor, if any.
    pub hot_spot: Option<Sphere>,
}

/// What a worker wears besides the vest ([`ActorState::color`]), 0–255 albedo.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dress {
    pub helmet: [u8; 3],
    pub trousers: [u8; 3],
}

impl Default for Dress {
    /// The uniform look: white helmet, navy trousers.
    fn default() -> Self {
        Self {
            helmet: [240, 240, 240],
            trousers: [40, 50, 90],
        }
    }
}

/// A polyline parameterised by distance along it.
#[derive(Debug, Clone)]
struct Route {
    points: Vec<Vector2<f64>>,
    cumulative_m: Vec<f64>,
}

impl Route {
    fn new(points: Vec<Vector2<f64>>) -> Self {
        let mut cumulative_m = Vec::with_capacity(points.len());
        let mut acc = 0.0;
        for (i, p) in points.iter().enumerate() {
            if i > 0 {
                acc += (p - points[i - 1]).norm();
            }
            cumulative_m.push(acc);
        }
        Self {
            points,
            cumulative_m,
        }
    }

    fn length_m(&self) -> f64 {
        self.cumulative_m.last().copied().unwrap_or(0.0)
    }

    /// Position and unit direction at `distance_m` (clamped to the route).
    fn at(&self, distance_m: f64) -> (Vector2<f64>, Vector2<f64>) {
        if self.points.len() < 2 {
            return (self.points[0], Vector2::new(1.0, 0.0));
        }
        let d = distance_m.clamp(0.0, self.length_m());
        let i = match self.cumulative_m.binary_search_by(|c| c.total_cmp(&d)) {
            Ok(i) => i.min(self.points.len() - 2),
            Err(i) => i.saturating_sub(1).min(self.points.len() - 2),
        };
        let a = self.points[i];
        let b = self.points[i + 1];
        let seg = self.cumulative_m[i + 1] - self.cumulative_m[i];
        let dir = if seg > 1e-9 {
            (b - a) / seg
        } else {
            Vector2::new(1.0, 0.0)
        };
        let f = if seg > 1e-9 {
            (d - self.cumulative_m[i]) / seg
        } else {
            0.0
        };
        (a + (b - a) * f, dir)
    }
}

/// How an actor moves.
#[derive(Debug, Clone)]
enum Motion {
    /// Walks a route at constant speed (with pauses at waypoints, folded into the route),
    /// standing still during `stand_s`.
    Walk {
        route: Route,
        speed_m_s: f64,
        stand_s: Vec<[f64; 2]>,
    },
    /// Drives a route only while the engine is on.
    Drive { route: Route, speed_m_s: f64 },
    /// Stands still.
    Fixed {
        position: Vector2<f64>,
        yaw_rad: f64,
    },
}

/// Static description of one actor.
#[derive(Debug, Clone)]
struct ActorDef {
    kind: ActorKind,
    class: String,
    shape: Shape,
    motion: Motion,
    body_c: f64,
    color: [u8; 3],
    dress: Dress,
    engine_on_s: Vec<[f64; 2]>,
    engine_c: f64,
    fuel_rate_l_per_h: f64,
    /// Hot spot relative to the footprint centre on the ground, in the actor frame.
    hot_spot: Option<(Vector3<f64>, f64, f64)>,
}

/// The world of a scenario.
#[derive(Debug, Clone)]
pub struct World {
    actors: Vec<ActorDef>,
    ambient_c: f64,
    duration_s: f64,
    terrain: Arc<Terrain>,
}

/// Total true activity over a time span, the inputs of the truth CO2.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrueActivity {
    /// Σ over workers of the time on site, hours.
    pub worker_hours: f64,
    /// Per machine: (kind, engine-on hours, fuel rate L/h from the scenario).
    pub machine_hours: Vec<(String, f64, f64)>,
}

const WORKER_COLORS: [[u8; 3]; 4] = [[250, 120, 20], [240, 220, 30], [60, 200, 80], [230, 60, 60]];

/// Vest colours of the random palette: hi-vis orange, yellow and lime first (what sites
/// mostly wear), then the colours some crews and visitors wear.
const VESTS: [[u8; 3]; 10] = [
    [250, 120, 20],
    [240, 220, 30],
    [160, 225, 40],
    [230, 60, 60],
    [40, 90, 210],
    [215, 60, 170],
    [235, 235, 230],
    [40, 160, 80],
    [120, 60, 170],
    [250, 170, 120],
];
/// Helmet colours (white, yellow, orange, blue, red, green).
const HELMETS: [[u8; 3]; 6] = [
    [240, 240, 240],
    [240, 210, 20],
    [245, 130, 20],
    [30, 80, 200],
    [210, 40, 40],
    [40, 150, 60],
];
/// Trousers (navy, black, khaki, grey, brown, denim).
const TROUSERS: [[u8; 3]; 6] = [
    [40, 50, 90],
    [35, 35, 38],
    [150, 135, 95],
    [110, 110, 115],
    [100, 70, 45],
    [70, 95, 140],
];
/// Machine liveries (the old yellow first).
const LIVERIES: [[u8; 3]; 6] = [
    [235, 190, 30],
    [240, 120, 25],
    [225, 225, 220],
    [200, 40, 35],
    [50, 120, 60],
    [40, 70, 150],
];

/// One worker's look: vest, dress and height, from the palette (`random`) or the old cycle
/// (`uniform`), with the entry's fixed colours/height on top. Every worker takes the same
/// number of draws whatever is fixed, so fixing one entry never changes the others' look.
fn dress_worker(
    rng: &mut ChaCha8Rng,
    mode: DressMode,
    index: usize,
    w: &WorkerSpec,
) -> ([u8; 3], Dress, f64) {
    let vest = VESTS[rng.random_range(0..VESTS.len())];
    let helmet = HELMETS[rng.random_range(0..HELMETS.len())];
    let trousers = TROUSERS[rng.random_range(0..TROUSERS.len())];
    let height = rng.random_range(1.55..1.95);
    let (vest, dress, height) = match mode {
        DressMode::Random => (vest, Dress { helmet, trousers }, height),
        DressMode::Uniform => (
            WORKER_COLORS[index % WORKER_COLORS.len()],
            Dress::default(),
            1.75,
        ),
    };
    (
        w.vest.unwrap_or(vest),
        Dress {
            helmet: w.helmet.unwrap_or(dress.helmet),
            trousers: w.trousers.unwrap_or(dress.trousers),
        },
        w.height_m.unwrap_or(height),
    )
}

fn random_route(
    rng: &mut ChaCha8Rng,
    area: [f64; 4],
    length_needed_m: f64,
    start: Option<Vector2<f64>>,
) -> Route {
    let pick = |rng: &mut ChaCha8Rng| {
        Vector2::new(
            rng.random_range(area[0]..area[2]),
            rng.random_range(area[1]..area[3]),
        )
    };
    let mut points = vec![start.unwrap_or_else(|| pick(rng))];
    let mut total = 0.0;
    // Bounded: at most 10 000 legs, far more than any scenario walks.
    while total < length_needed_m && points.len() < 10_000 {
        let last = points[points.len() - 1];
        let next = pick(rng);
        let d = (next - last).norm();
        if d < 3.0 {
            continue;
        }
        total += d;
        points.push(next);
    }
    Route::new(points)
}

fn ping_pong(points: &[[f64; 2]], length_needed_m: f64) -> Route {
    let pts: Vec<Vector2<f64>> = points.iter().map(|p| Vector2::new(p[0], p[1])).collect();
    if pts.len() < 2 {
        return Route::new(pts);
    }
    let one_way = Route::new(pts.clone()).length_m().max(1e-6);
    let legs = ((length_needed_m / one_way).ceil() as usize + 1).min(10_000);
    let mut out = pts.clone();
    for leg in 1..legs {
        let next: Vec<_> = if leg % 2 == 1 {
            pts.iter().rev().skip(1).copied().collect()
        } else {
            pts.iter().skip(1).copied().collect()
        };
        out.extend(next);
    }
    Route::new(out)
}

impl World {
    /// Builds the world of a scenario (deterministic in its seed).
    pub fn new(scenario: &Scenario) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(scenario.seed ^ 0x5157_0001);
        let [sx, sy] = scenario.site.size_m;
        let default_area = [
            4.0_f64.min(sx / 4.0),
            4.0_f64.min(sy / 4.0),
            sx - 4.0_f64.min(sx / 4.0),
            sy - 4.0_f64.min(sy / 4.0),
        ];
        // The palette has its own stream, so dressing never moves a route.
        let mut palette = ChaCha8Rng::seed_from_u64(
            scenario.appearance.seed.unwrap_or(scenario.seed) ^ 0xd7e5_5e5d,
        );
        let mode = scenario.appearance.dress;
        let mut actors = Vec::new();
        let margin_s = scenario.duration_s + 10.0;
        for w in &scenario.workers {
            for _ in 0..w.count {
                let route = worker_route(&mut rng, w, default_area, margin_s);
                let (color, dress, height_m) = dress_worker(&mut palette, mode, actors.len(), w);
                actors.push(ActorDef {
                    kind: ActorKind::Worker,
                    class: "worker".into(),
                    shape: Shape::Cylinder {
                        radius_m: 0.25,
                        height_m,
                    },
                    motion: Motion::Walk {
                        route,
                        speed_m_s: w.speed_m_s,
                        stand_s: w.stand_s.clone(),
                    },
                    body_c: 31.0,
                    color,
                    dress,
                    engine_on_s: Vec::new(),
                    engine_c: 0.0,
                    fuel_rate_l_per_h: 0.0,
                    hot_spot: None,
                });
            }
        }
        for m in &scenario.machines {
            for _ in 0..m.count {
                let need = m.speed_m_s * margin_s;
                let route = match &m.waypoints {
                    Some(p) => ping_pong(p, need),
                    None => random_route(&mut rng, m.area_m.unwrap_or(default_area), need, None),
                };
                let livery = LIVERIES[palette.random_range(0..LIVERIES.len())];
                let livery = m.livery.unwrap_or(match mode {
                    DressMode::Random => livery,
                    DressMode::Uniform => LIVERIES[0],
                });
                actors.push(ActorDef {
                    kind: ActorKind::Machine,
                    class: m.kind.clone(),
                    shape: Shape::Cuboid { size_m: m.size_m },
                    motion: Motion::Drive {
                        route,
                        speed_m_s: m.speed_m_s,
                    },
                    body_c: scenario.site.ambient_c + 4.0,
                    color: livery,
                    dress: Dress::default(),
                    engine_on_s: m
                        .engine_on_s
                        .clone()
                        .unwrap_or_else(|| vec![[0.0, scenario.duration_s + 1e6]]),
                    engine_c: m.engine_c,
                    fuel_rate_l_per_h: m.fuel_rate_l_per_h,
                    hot_spot: None,
                });
            }
        }
        for e in &scenario.equipment {
            actors.push(ActorDef {
                kind: ActorKind::Equipment,
                class: e.kind.clone(),
                shape: Shape::Cuboid { size_m: e.size_m },
                motion: Motion::Fixed {
                    position: Vector2::new(e.position_m[0], e.position_m[1]),
                    yaw_rad: e.yaw_deg.to_radians(),
                },
                body_c: e.temperature_c,
                color: [150, 155, 160],
                dress: Dress::default(),
                engine_on_s: Vec::new(),
                engine_c: 0.0,
                fuel_rate_l_per_h: 0.0,
                hot_spot: e.hot_spot.as_ref().map(|h| {
                    (
                        Vector3::new(h.offset_m[0], h.offset_m[1], h.offset_m[2]),
                        h.radius_m,
                        h.temperature_c,
                    )
                }),
            });
        }
        // The spec was checked by `Scenario::validate`; a spec built in code that does not
        // rasterise is a bug, reported loudly instead of silently flattening the site.
        let terrain = terrain_of(&scenario.terrain).unwrap_or_else(|e| {
            tracing::error!("scenario terrain does not rasterise ({e}); using flat ground");
            Terrain::default()
        });
        Self {
            actors,
            ambient_c: scenario.site.ambient_c,
            duration_s: scenario.duration_s,
            terrain: Arc::new(terrain),
        }
    }

    /// The true ground every actor stands on (shared with views and renderers).
    pub fn terrain(&self) -> &Arc<Terrain> {
        &self.terrain
    }

    /// Number of actors.
    pub fn len(&self) -> usize {
        self.actors.len()
    }

    /// Whether the world has no actors.
    pub fn is_empty(&self) -> bool {
        self.actors.is_empty()
    }

    /// Engine-on seconds of actor `def` within `[0, t_s]`.
    fn engine_seconds(def: &ActorDef, t_s: f64) -> f64 {
        def.engine_on_s
            .iter()
            .map(|[a, b]| (b.min(t_s) - a.max(0.0)).max(0.0))
            .sum()
    }

    fn engine_on(def: &ActorDef, t_s: f64) -> bool {
        def.engine_on_s.iter().any(|[a, b]| t_s >= *a && t_s < *b)
    }

    /// Every actor at simulated time `t_s` (seconds since the scenario start).
    pub fn state_at(&self, t_s: f64) -> Vec<ActorState> {
        self.actors
            .iter()
            .enumerate()
            .map(|(i, def)| self.actor_at(i, def, t_s))
            .collect()
    }

    fn actor_at(&self, i: usize, def: &ActorDef, t_s: f64) -> ActorState {
        let engine_on = def.kind == ActorKind::Machine && Self::engine_on(def, t_s);
        let (pos, dir, speed) = match &def.motion {
            Motion::Walk {
                route,
                speed_m_s,
                stand_s,
            } => {
                let stood: f64 = stand_s
                    .iter()
                    .map(|[a, b]| (b.min(t_s) - a.max(0.0)).max(0.0))
                    .sum();
                let standing = stand_s.iter().any(|[a, b]| t_s >= *a && t_s < *b);
                let (p, d) = route.at(speed_m_s * (t_s - stood));
                (p, d, if standing { 0.0 } else { *speed_m_s })
            }
            Motion::Drive { route, speed_m_s } => {
                let (p, d) = route.at(speed_m_s * Self::engine_seconds(def, t_s));
                (p, d, if engine_on { *speed_m_s } else { 0.0 })
            }
            Motion::Fixed { position, yaw_rad } => {
                (*position, Vector2::new(yaw_rad.cos(), yaw_rad.sin()), 0.0)
            }
        };
        let yaw_rad = dir.y.atan2(dir.x);
        let position_in_site = Vector3::new(pos.x, pos.y, self.terrain.height_at(pos.x, pos.y));
        let hot_spot = def.hot_spot.map(|(offset, radius_m, temperature_c)| {
            let (s, c) = yaw_rad.sin_cos();
            let rotated = Vector3::new(
                c * offset.x - s * offset.y,
                s * offset.x + c * offset.y,
                offset.z,
            );
            Sphere {
                center_in_site: position_in_site + rotated,
                radius_m,
                temperature_c,
            }
        });
        ActorState {
            id: i as u32,
            kind: def.kind,
            class: def.class.clone(),
            position_in_site,
            yaw_rad,
            velocity_m_s: dir * speed,
            shape: def.shape,
            body_c: def.body_c,
            engine_on,
            engine_c: if engine_on {
                def.engine_c
            } else {
                self.ambient_c + 6.0
            },
            color: def.color,
            dress: def.dress,
            hot_spot,
        }
    }

    /// True activity between the start and `t_s` (clamped to the scenario's duration).
    pub fn activity_until(&self, t_s: f64) -> TrueActivity {
        let t = t_s.clamp(0.0, self.duration_s);
        let mut out = TrueActivity::default();
        for def in &self.actors {
            match def.kind {
                ActorKind::Worker => out.worker_hours += t / 3600.0,
                ActorKind::Machine => out.machine_hours.push((
                    def.class.clone(),
                    Self::engine_seconds(def, t) / 3600.0,
                    def.fuel_rate_l_per_h,
                )),
                ActorKind::Equipment => {}
            }
        }
        out
    }
}

/// The scenario's terrain: the plane, plus (when there are pads or trenches) a grid of
/// `cell_m` over their bounding box with one empty cell of margin, so the grid meets the
/// plane continuously. Overlapping pads: the highest counts; overlapping trenches: the
/// deepest; a trench across a pad cuts into it.
pub fn terrain_of(spec: &TerrainSpec) -> Result<Terrain, TerrainError> {
    let plane = Plane {
        z0_m: spec.z0_m,
        slope_x: spec.slope_x_pct / 100.0,
        slope_y: spec.slope_y_pct / 100.0,
    };
    let mut bounds = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
    let mut grow = |x: f64, y: f64, r: f64| {
        bounds = [
            bounds[0].min(x - r),
            bounds[1].min(y - r),
            bounds[2].max(x + r),
            bounds[3].max(y + r),
        ];
    };
    for p in &spec.pads {
        let r = 0.5 * p.size_m[0].hypot(p.size_m[1]) + p.ramp_m;
        grow(p.center_m[0], p.center_m[1], r);
    }
    for t in &spec.trenches {
        let r = 0.5 * t.width_m + t.ramp_m;
        grow(t.from_m[0], t.from_m[1], r);
        grow(t.to_m[0], t.to_m[1], r);
    }
    if spec.pads.is_empty() && spec.trenches.is_empty() {
        return Terrain::new(plane, None);
    }
    let c = spec.cell_m;
    let x0 = (bounds[0] / c).floor() * c - c;
    let y0 = (bounds[1] / c).floor() * c - c;
    let nx = ((bounds[2] - x0) / c).ceil() as usize + 2;
    let ny = ((bounds[3] - y0) / c).ceil() as usize + 2;
    let mut heights_m = Vec::with_capacity(nx * ny);
    for iy in 0..ny {
        for ix in 0..nx {
            let (x, y) = (x0 + ix as f64 * c, y0 + iy as f64 * c);
            heights_m.push(feature_height_m(spec, x, y));
        }
    }
    Terrain::new(
        plane,
        Some(HeightGrid::new([x0, y0], c, nx, ny, heights_m)?),
    )
}

/// Height of the pads and trenches above the plane at `(x, y)`, metres.
fn feature_height_m(spec: &TerrainSpec, x: f64, y: f64) -> f64 {
    // 1 on the top (bottom), falling linearly to 0 across the ramp of width `ramp`.
    let profile = |outside_m: f64, ramp: f64| {
        if outside_m <= 0.0 {
            1.0
        } else if ramp > 0.0 {
            (1.0 - outside_m / ramp).max(0.0)
        } else {
            0.0
        }
    };
    let mut pad: f64 = 0.0;
    for p in &spec.pads {
        let (s, co) = p.yaw_deg.to_radians().sin_cos();
        let (dx, dy) = (x - p.center_m[0], y - p.center_m[1]);
        let (lx, ly) = (co * dx + s * dy, -s * dx + co * dy);
        let ox = (lx.abs() - p.size_m[0] / 2.0).max(0.0);
        let oy = (ly.abs() - p.size_m[1] / 2.0).max(0.0);
        let h = p.height_m * profile(ox.hypot(oy), p.ramp_m);
        if h.abs() > pad.abs() {
            pad = h;
        }
    }
    let mut trench: f64 = 0.0;
    for t in &spec.trenches {
        let a = Vector2::new(t.from_m[0], t.from_m[1]);
        let ab = Vector2::new(t.to_m[0], t.to_m[1]) - a;
        let ap = Vector2::new(x, y) - a;
        let f = if ab.norm_squared() > 1e-12 {
            (ap.dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let dist = (ap - ab * f).norm();
        let h = -t.depth_m * profile(dist - t.width_m / 2.0, t.ramp_m);
        trench = trench.min(h);
    }
    pad + trench
}

fn worker_route(rng: &mut ChaCha8Rng, w: &WorkerSpec, area: [f64; 4], margin_s: f64) -> Route {
    let need = w.speed_m_s * margin_s;
    match &w.waypoints {
        Some(p) => ping_pong(p, need),
        None => random_route(rng, w.area_m.unwrap_or(area), need, None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn scenario(extra: &str) -> Scenario {
        let text = format!(
            r#"
name = "w"
seed = 3
duration_s = 60.0
[site]
size_m = [40.0, 30.0]
[cameras]
count = 1
rgb = {{ width = 64, height = 48, hfov_deg = 60.0 }}
ir = {{ width = 32, height = 24, hfov_deg = 50.0 }}
{extra}
"#
        );
        Scenario::from_toml(&text, Path::new("w.toml")).unwrap()
    }

    #[test]
    fn a_worker_stands_still_in_its_stand_intervals_and_walks_on() {
        let s = scenario(
            "[[workers]]\nwaypoints = [[0.0, 0.0], [20.0, 0.0]]\nspeed_m_s = 1.0\nstand_s = [[4.0, 9.0]]",
        );
        let w = World::new(&s);
        for t in [4.0, 6.0, 8.9] {
            let a = &w.state_at(t)[0];
            assert!((a.position_in_site.x - 4.0).abs() < 1e-9, "{t}");
            assert_eq!(a.velocity_m_s.norm(), 0.0);
        }
        let a = &w.state_at(11.0)[0];
        assert!((a.position_in_site.x - 6.0).abs() < 1e-9);
        assert!((a.velocity_m_s.norm() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn palette_dresses_workers_apart_and_uniform_keeps_the_old_look() {
        let s = scenario("[[workers]]\ncount = 12");
        let w = World::new(&s);
        let states = w.state_at(0.0);
        let mut looks: Vec<_> = states
            .iter()
            .map(|a| (a.color, a.dress.helmet, a.dress.trousers))
            .collect();
        looks.sort();
        looks.dedup();
        assert!(looks.len() >= 10, "{looks:?}");
        for a in &states {
            let h = a.shape.height_m();
            assert!((1.55..1.95).contains(&h), "{h}");
        }
        // Fixed vest on an entry; the others keep their draws.
        let fixed = World::new(&scenario(
            "[[workers]]\ncount = 12\nvest = [1, 2, 3]\nheight_m = 1.8",
        ));
        for (a, b) in fixed.state_at(0.0).iter().zip(&states) {
            assert_eq!(a.color, [1, 2, 3]);
            assert_eq!(a.dress, b.dress);
            assert_eq!(a.shape.height_m(), 1.8);
        }
        let uniform = World::new(&scenario(
            "[appearance]\ndress = \"uniform\"\n[[workers]]\ncount = 5",
        ));
        let u = uniform.state_at(0.0);
        assert_eq!(u[0].color, u[4].color);
        assert_eq!(u[1].dress, Dress::default());
        assert_eq!(u[2].shape.height_m(), 1.75);
    }

    #[test]
    fn walker_follows_route_at_its_speed() {
        let s = scenario("[[workers]]\nwaypoints = [[0.0, 0.0], [10.0, 0.0]]\nspeed_m_s = 1.0");
        let w = World::new(&s);
        let a = &w.state_at(4.0)[0];
        assert!((a.position_in_site.x - 4.0).abs() < 1e-9);
        // Back and forth: at 14 s it is on the way back at x = 6.
        let b = &w.state_at(14.0)[0];
        assert!(
            (b.position_in_site.x - 6.0).abs() < 1e-9,
            "{}",
            b.position_in_site
        );
        assert!(b.velocity_m_s.x < 0.0);
    }

    #[test]
    fn machine_moves_only_with_engine_on_and_counts_hours() {
        let s = scenario(
            "[[machines]]\nkind = \"excavator\"\nsize_m = [6.0, 3.0, 3.0]\nwaypoints = [[0.0, 5.0], [30.0, 5.0]]\nspeed_m_s = 2.0\nengine_on_s = [[0.0, 5.0], [20.0, 30.0]]",
        );
        let w = World::new(&s);
        let at10 = w.state_at(10.0)[0].position_in_site.x;
        let at15 = w.state_at(15.0)[0].position_in_site.x;
        assert_eq!(at10, at15, "engine off: machine stands");
        assert!((at10 - 10.0).abs() < 1e-9);
        let act = w.activity_until(60.0);
        assert!((act.machine_hours[0].1 - 15.0 / 3600.0).abs() < 1e-12);
    }

    const RELIEF: &str = r#"
[terrain]
z0_m = 0.5
slope_x_pct = 2.0
[[terrain.pads]]
center_m = [20.0, 10.0]
size_m = [4.0, 3.0]
height_m = 0.4
ramp_m = 0.4
[[terrain.trenches]]
from_m = [5.0, 20.0]
to_m = [35.0, 20.0]
width_m = 1.0
depth_m = 0.6
[[equipment]]
kind = "transformer"
position_m = [20.0, 10.0]
size_m = [2.6, 1.8, 2.4]
hot_spot = { offset_m = [0.6, 0.0, 2.75], radius_m = 0.35, temperature_c = 96.0 }
[[workers]]
waypoints = [[0.0, 5.0], [40.0, 5.0]]
speed_m_s = 1.0
"#;

    #[test]
    fn terrain_rasterises_pads_trenches_and_the_plane() {
        let s = scenario(RELIEF);
        let t = terrain_of(&s.terrain).unwrap();
        let plane = |x: f64| 0.5 + 0.02 * x;
        // Pad top (the whole flat top, corners included), half-way down the chamfer, beyond.
        for (x, y) in [(20.0, 10.0), (21.9, 11.4), (18.1, 8.6)] {
            assert!(
                (t.height_at(x, y) - (plane(x) + 0.4)).abs() < 1e-9,
                "{x},{y}"
            );
        }
        assert!((t.height_at(22.2, 10.0) - (plane(22.2) + 0.2)).abs() < 0.02);
        assert!((t.height_at(23.0, 10.0) - plane(23.0)).abs() < 1e-9);
        // Trench bottom and bank; far away the plane alone (outside the grid).
        assert!((t.height_at(12.0, 20.3) - (plane(12.0) - 0.6)).abs() < 1e-9);
        // A bank narrower than a cell spans one cell: half depth between its nodes.
        assert!((t.height_at(12.0, 20.625) - (plane(12.0) - 0.3)).abs() < 1e-9);
        assert_eq!(t.height_at(-30.0, -30.0), plane(-30.0));
        assert!(terrain_of(&scenario("").terrain).unwrap().is_flat());
    }

    #[test]
    fn actors_stand_on_the_terrain_and_hot_spots_rise_with_the_pad() {
        let w = World::new(&scenario(RELIEF));
        for t_s in [0.0, 7.3, 21.0] {
            for a in w.state_at(t_s) {
                let p = a.position_in_site;
                assert_eq!(p.z, w.terrain().height_at(p.x, p.y), "{:?}", a.kind);
            }
        }
        let tr = &w.state_at(3.0)[1];
        assert_eq!(tr.kind, ActorKind::Equipment);
        let top = 0.5 + 0.02 * 20.0 + 0.4;
        assert!((tr.position_in_site.z - top).abs() < 1e-9);
        let hot = tr.hot_spot.unwrap().center_in_site;
        assert!((hot.z - (top + 2.75)).abs() < 1e-9, "{hot}");
        // The walker's x, y follow the route as on flat ground; z follows the slope.
        let walker = &w.state_at(4.0)[0];
        assert!((walker.position_in_site.x - 4.0).abs() < 1e-9);
        assert!((walker.position_in_site.z - (0.5 + 0.08)).abs() < 1e-9);
    }

    #[test]
    fn a_bad_trench_is_a_scenario_error_naming_it() {
        let text = RELIEF.replace("depth_m = 0.6", "depth_m = -0.6");
        let full = format!(
            "name = \"w\"\nseed = 3\nduration_s = 60.0\n[site]\nsize_m = [40.0, 30.0]\n\
             [cameras]\ncount = 1\nrgb = {{ width = 64, height = 48, hfov_deg = 60.0 }}\n\
             ir = {{ width = 32, height = 24, hfov_deg = 50.0 }}\n{text}"
        );
        let err = Scenario::from_toml(&full, Path::new("w.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("terrain.trenches[0]"), "{err}");
    }

    #[test]
    fn random_walks_stay_in_their_area_and_are_deterministic() {
        let s = scenario("[[workers]]\ncount = 5\narea_m = [5.0, 5.0, 35.0, 25.0]");
        let w1 = World::new(&s);
        let w2 = World::new(&s);
        for t in [0.0, 7.5, 33.3, 59.9] {
            let a = w1.state_at(t);
            assert_eq!(a, w2.state_at(t));
            for x in &a {
                let p = x.position_in_site;
                assert!(
                    p.x >= 5.0 && p.x <= 35.0 && p.y >= 5.0 && p.y <= 25.0,
                    "{p}"
                );
            }
        }
        assert!((w1.activity_until(30.0).worker_hours - 5.0 * 30.0 / 3600.0).abs() < 1e-12);
    }
}
