//! Cross-camera association: detections of one class from different views are matched as an
//! assignment problem on ray distances (plus ground-fix distance for objects on the ground),
//! so one worker seen by four cameras becomes one object and two workers standing close stay
//! two (S2 Fig. 5.4). Each cluster is then turned into one 3D fix.

use super::geom::{angle_deg, ray_ray, triangulate, Ray};
use crate::hungarian;
use geometry::terrain::Terrain;
use geometry::undistort::BorderContact;
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use std::sync::Arc;

/// One detection (or heat spot) of one view, turned into site-frame rays.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Index of the view (one camera at one capture) within the frame set.
    pub view: usize,
    /// Capture time of the view, host clock, UTC µs: free-running cameras do not share an
    /// instant, so each observation is placed at its own.
    pub time_us: u64,
    /// Site class name.
    pub class: String,
    /// Association group: observations of one group may be one object (all machine classes
    /// share a group, since detectors confuse them; other classes are their own group).
    pub group: String,
    /// Stands on the ground (workers, machines, equipment): ground fix from the box bottom.
    pub on_ground: bool,
    /// Ray through the box centre (or heat-spot centroid).
    pub centre: Ray,
    /// Ray through the bottom-centre of the box.
    pub foot: Ray,
    /// Ray through the top-centre of the box.
    pub top: Ray,
    /// Angular std of the box-centre measurement, radians.
    pub sigma_rad: f64,
    /// Horizontal radius of the object's footprint: the box bottom sees its near edge, so a
    /// single-view ground fix is pushed this far away from the camera, metres.
    pub footprint_radius_m: f64,
    /// Half the box's width as an angle at the camera, radians (0 for heat spots): with the
    /// range it gives the object's horizontal extent across the view.
    pub half_width_rad: f64,
    /// Confidence 0..1.
    pub score: f64,
    /// Borders of the raw frame the box (or heat spot) touches: cut by the frame edge, its
    /// centre is not the object's.
    pub cut: BorderContact,
    /// The box's bottom edge lies on a nearer detection of the same view: the box ends at the
    /// occluder, so its bottom is not the object's foot.
    pub foot_hidden: bool,
    /// An upright object whose box width is its footprint (equipment): a single view's ground
    /// fix is pushed back by the box's half-width at its range, not by `footprint_radius_m`.
    pub footprint_from_width: bool,
}

/// Objects with a footprint radius of at least this (machines, equipment) are big: a box of
/// theirs cut by the frame edge is centred metres off them, metres.
pub const BIG_OBJECT_RADIUS_M: f64 = 0.5;

/// Largest footprint radius a box's width may give, metres (a transformer seen broadside).
const MAX_FOOTPRINT_FROM_WIDTH_M: f64 = 1.5;

/// 1σ of an equipment box's footprint push per metre of push: the depth of a rectangle
/// along the view differs from its half-width across it by up to a third (2.6 × 1.8 m).
const PUSH_SIGMA_PER_M: f64 = 0.3;

/// 1σ of a seeded (tracked) equipment item's ground point, metres: a static object's track
/// has settled to a decimetre.
const SEED_GROUND_SIGMA_M: f64 = 0.1;

/// A single view's range from its box bottom is uncertain by at least this much, metres: the
/// bottom edge's jitter at the detector's scale and partial occlusion (a modal box ends at
/// the occluder) put it there even close to the mast.
const MIN_VIEW_RANGE_SIGMA_M: f64 = 0.3;

/// A view's horizontal frame at a point `at`: unit directions along and across the view's
/// box-centre ray, the point relative to the camera, and the ray's angular noise across the
/// view at that range, metres.
pub struct ViewFrame {
    pub along: Vector3<f64>,
    pub across: Vector3<f64>,
    pub rel: Vector3<f64>,
    pub range_m: f64,
    pub lateral_m: f64,
}

impl ViewFrame {
    /// The frame of view `o` at `at`.
    pub fn at(o: &Observation, at: &Vector3<f64>) -> Self {
        let d = Vector3::new(o.centre.dir.x, o.centre.dir.y, 0.0);
        let along = d.try_normalize(1e-9).unwrap_or_else(Vector3::x);
        let rel = at - o.centre.origin_m;
        let range_m = Vector3::new(rel.x, rel.y, 0.0).norm();
        Self {
            along,
            across: Vector3::new(-along.y, along.x, 0.0),
            rel,
            range_m,
            lateral_m: (range_m * o.sigma_rad).max(0.02),
        }
    }

    /// 1σ of a box-bottom ground fix along the view, metres: `range² / height · σ_bottom`,
    /// the bottom edge's noise twice the centre's, at least [`MIN_VIEW_RANGE_SIGMA_M`].
    pub fn range_sigma_m(&self, o: &Observation) -> f64 {
        let height_m = (-self.rel.z).max(0.5);
        (self.range_m * self.range_m / height_m * 2.0 * o.sigma_rad).max(MIN_VIEW_RANGE_SIGMA_M)
    }

    /// Covariance with `along_sigma_m` along the view, the ray's noise across it and 5 cm in
    /// height.
    pub fn cov(&self, along_sigma_m: f64) -> Matrix3<f64> {
        self.along * self.along.transpose() * along_sigma_m.powi(2)
            + self.across * self.across.transpose() * self.lateral_m.powi(2)
            + Vector3::z() * Vector3::z().transpose() * 0.05f64.powi(2)
    }
}

/// Covariance of a single view's ground fix `ground_m`: across the view, the box-centre ray's
/// angular noise at the fix's range; along it, the range error of a box-bottom fix
/// (`range² / height · σ_bottom`, the bottom edge's noise twice the centre's, at least
/// [`MIN_VIEW_RANGE_SIGMA_M`]) together with `footprint_sigma_m`, the doubt in how far the
/// object's axis is behind its near edge; 5 cm in height.
pub fn single_view_cov(
    o: &Observation,
    ground_m: &Vector3<f64>,
    footprint_sigma_m: f64,
) -> Matrix3<f64> {
    let f = ViewFrame::at(o, ground_m);
    f.cov(f.range_sigma_m(o).hypot(footprint_sigma_m))
}

/// How far each seen foot of `members` (its single-view ground fix) lies from `point_m`
/// along its own view, with that fix's 1σ along the view (range and footprint): a view of
/// the object itself agrees within a few σ; a view of a neighbour paired in by a ray that
/// happens to pass `point_m` does not. Views without a seen foot are left out.
pub fn foot_offsets(
    obs: &[Observation],
    members: &[usize],
    point_m: &Vector3<f64>,
    p: &AssocParams,
) -> Vec<(f64, f64)> {
    members
        .iter()
        .map(|&i| &obs[i])
        .filter(|o| o.on_ground && o.foot_seen())
        .filter_map(|o| {
            let g = o.ground_point(p)?;
            let f = ViewFrame::at(o, &g);
            Some((
                f.along.dot(&horizontal(g - point_m)),
                f.range_sigma_m(o).hypot(o.push_sigma_m(&g)),
            ))
        })
        .collect()
}

/// Parameters of association and fixing.
#[derive(Debug, Clone, PartialEq)]
pub struct AssocParams {
    /// Rays farther apart than this are never the same object, metres.
    pub max_ray_distance_m: f64,
    /// Intersections sharper than this are not triangulated, degrees.
    pub min_angle_deg: f64,
    /// The ground (the site file's terrain): ground fixes, the below-ground and height gates.
    pub terrain: Arc<Terrain>,
    /// Single-view ground fixes beyond this range are not made, metres.
    pub max_range_m: f64,
}

impl AssocParams {
    /// Ground height under `(x, y)`, metres.
    pub fn ground_z_at(&self, x_m: f64, y_m: f64) -> f64 {
        self.terrain.height_at(x_m, y_m)
    }

    /// `point` with its z put on the ground under it.
    pub fn on_ground(&self, point: Vector3<f64>) -> Vector3<f64> {
        Vector3::new(point.x, point.y, self.ground_z_at(point.x, point.y))
    }
}

impl Default for AssocParams {
    fn default() -> Self {
        Self {
            max_ray_distance_m: 0.6,
            min_angle_deg: 2.0,
            terrain: Arc::new(Terrain::default()),
            max_range_m: 150.0,
        }
    }
}

impl Observation {
    /// Largest ray distance at which this observation may join a cluster: big objects (a
    /// 7 m truck) have box-centre rays that miss each other by up to their half-size, metres.
    pub fn ray_gate_m(&self, p: &AssocParams) -> f64 {
        p.max_ray_distance_m.max(1.5 * self.footprint_radius_m)
    }

    /// Whether the box bottom is the object's foot: neither the frame edge nor a nearer
    /// detection cut it.
    pub fn foot_seen(&self) -> bool {
        !self.cut.bottom && !self.foot_hidden
    }

    /// 1σ of the push from the box bottom's near edge to the object's axis, metres (a
    /// third of the footprint radius, at least 0.1).
    pub fn footprint_sigma_m(&self) -> f64 {
        (0.3 * self.footprint_radius_m).max(0.1)
    }

    /// How far the ground fix of this view's box bottom is pushed back from the near edge to
    /// the object's axis, and that push's 1σ, metres, at `slant_range_m` from the camera.
    /// Equipment (`footprint_from_width`): the box's half-width at that range, at most
    /// [`MAX_FOOTPRINT_FROM_WIDTH_M`]; its doubt scales with it (a rectangle's depth along
    /// the view is not its width across it: a 2.6 × 1.8 m transformer seen broadside is 1.3 m
    /// wide and 0.9 m deep) plus whatever the cap cut off. Others: the kind's footprint radius.
    pub fn footprint_push_m(&self, slant_range_m: f64) -> (f64, f64) {
        if self.footprint_from_width && self.half_width_rad > 0.0 {
            let w = (slant_range_m * self.half_width_rad.tan()).max(0.0);
            let push = w.clamp(0.1, MAX_FOOTPRINT_FROM_WIDTH_M);
            let sigma = (PUSH_SIGMA_PER_M * w).hypot(w - push).max(0.1);
            return (push, sigma);
        }
        (self.footprint_radius_m, self.footprint_sigma_m())
    }

    /// How far another ground point (a cluster's, a track's, 1σ `reference_sigma_m` along
    /// this view) may be from this view's ground point `ground` and still be the same object,
    /// metres. Equipment stands in rows a metre or two apart: the two points' own spread (3σ)
    /// and the footprint, not a fixed slack, or a view of one item joins its neighbour's.
    /// Anything else: a slack that grows with range (single-view ground fixes stretch along
    /// the ray).
    pub fn ground_gate_m(&self, ground: &Vector3<f64>, reference_sigma_m: f64) -> f64 {
        if self.footprint_from_width {
            let sigma = ViewFrame::at(self, ground)
                .range_sigma_m(self)
                .hypot(self.push_sigma_m(ground))
                .hypot(reference_sigma_m);
            3.0 * sigma + self.footprint_radius_m
        } else {
            let range = (ground - self.foot.origin_m).norm();
            1.0 + 0.05 * range + 2.0 * self.footprint_radius_m
        }
    }

    /// 1σ of the footprint push of this view's ground fix at `at` ([`Self::footprint_push_m`]).
    pub fn push_sigma_m(&self, at: &Vector3<f64>) -> f64 {
        self.footprint_push_m((at - self.foot.origin_m).norm()).1
    }

    /// 1σ of where the object's axis lies behind the near edge its box bottom sees, for its
    /// ground fix at `at`, metres: for equipment the push's own doubt
    /// ([`Self::footprint_push_m`]); a third of the footprint radius for workers; for a
    /// machine, between half its width and half its length, so its box's half-width at that
    /// range (its extent across the view) together with a metre (a 7 m truck seen end-on is
    /// 3.5 m deep).
    pub fn depth_sigma_m(&self, at: &Vector3<f64>) -> f64 {
        if self.footprint_from_width {
            return self.push_sigma_m(at);
        }
        if self.footprint_radius_m < BIG_OBJECT_RADIUS_M {
            return self.footprint_sigma_m();
        }
        let range_m = ViewFrame::at(self, at).range_m;
        (range_m * self.half_width_rad.tan()).hypot(1.0)
    }

    /// Ground fix of the box bottom, pushed back by the footprint radius (the bottom sees
    /// the near edge).
    pub fn ground_point(&self, p: &AssocParams) -> Option<Vector3<f64>> {
        let g = p
            .terrain
            .intersect_ray(&self.foot.origin_m, &self.foot.dir, p.max_range_m)?;
        let h = Vector3::new(self.foot.dir.x, self.foot.dir.y, 0.0);
        let n = h.norm();
        if n <= 1e-9 {
            return Some(g);
        }
        let (radius, _) = self.footprint_push_m((g - self.foot.origin_m).norm());
        Some(p.on_ground(g + h / n * radius))
    }
}

/// A live track offered to association: its class, its predicted ground position at
/// `time_us` and its velocity, so that it can be placed at each view's own capture time.
#[derive(Debug, Clone, PartialEq)]
pub struct Seed {
    /// Association group of the track (see [`Observation::group`]).
    pub group: String,
    pub point_m: Vector3<f64>,
    pub velocity_m_s: Vector3<f64>,
    /// Instant of `point_m`, host clock, UTC µs.
    pub time_us: u64,
}

impl Seed {
    /// The track's predicted position at `time_us` (constant velocity, horizontal).
    pub fn point_at(&self, time_us: u64) -> Vector3<f64> {
        let dt_s = (time_us as f64 - self.time_us as f64) / 1e6;
        self.point_m + horizontal(self.velocity_m_s) * dt_s
    }
}

/// A cluster being built: members, triangulated centre, seed index.
type Building = (Vec<usize>, Option<Vector3<f64>>, Option<usize>);

/// Indices into the observation slice that are one object.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Cluster {
    pub members: Vec<usize>,
    /// Index into `seeds` of the track this cluster grew from: its fix belongs to that track,
    /// so the tracker need not match it again (a second, independent matching is where two
    /// close workers used to swap identities).
    pub seed: Option<usize>,
}

/// A 3D fix of one cluster.
#[derive(Debug, Clone, PartialEq)]
pub struct Fix {
    pub class: String,
    /// Position: for objects on the ground the ground point under the object's centre
    /// (z = ground); otherwise the triangulated centre.
    pub point_m: Vector3<f64>,
    /// Triangulated 3D centre when ≥ 2 views allowed it.
    pub centre_m: Option<Vector3<f64>>,
    pub cov_m2: Matrix3<f64>,
    /// Views in the cluster.
    pub views: u32,
    /// Triangulated (true) or a single-view / fallback ground fix (false).
    pub triangulated: bool,
    /// Height of the object's top above the ground, metres, when triangulated.
    pub height_m: Option<f64>,
    /// Horizontal half-extent of the object from its boxes' widths at the fixed range (median
    /// over views), metres, when triangulated.
    pub radius_m: Option<f64>,
    pub members: Vec<usize>,
}

fn horizontal(v: Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.x, v.y, 0.0)
}

/// Groups observations of the same class across views; never two members of one view.
///
/// `seeds` are live tracks: they start as empty clusters, so detections of a known object in
/// different views join through its track rather than through each other (what keeps two
/// close workers apart); each view is compared with the track at that view's capture time.
pub fn associate(obs: &[Observation], p: &AssocParams, seeds: &[Seed]) -> Vec<Cluster> {
    let mut groups: Vec<&str> = obs.iter().map(|o| o.group.as_str()).collect();
    groups.sort_unstable();
    groups.dedup();
    let mut out = Vec::new();
    for group in groups {
        let idx: Vec<usize> = (0..obs.len()).filter(|&i| obs[i].group == group).collect();
        let mut views: Vec<usize> = idx.iter().map(|&i| obs[i].view).collect();
        views.sort_unstable();
        views.dedup();
        // Views with most detections first: they seed the clusters.
        views
            .sort_by_key(|v| std::cmp::Reverse(idx.iter().filter(|&&i| obs[i].view == *v).count()));
        let mut clusters: Vec<Building> = seeds
            .iter()
            .enumerate()
            .filter(|(_, s)| s.group == group)
            .map(|(k, _)| (Vec::new(), None, Some(k)))
            .collect();
        for view in views {
            let members: Vec<usize> = idx
                .iter()
                .copied()
                .filter(|&i| obs[i].view == view)
                .collect();
            if clusters.is_empty() {
                clusters.extend(members.iter().map(|&i| (vec![i], None, None)));
                continue;
            }
            let rows = clusters.len();
            let cols = members.len();
            let mut costs = vec![f64::INFINITY; rows * cols];
            for (r, (cl, centre, seed)) in clusters.iter().enumerate() {
                for (c, &m) in members.iter().enumerate() {
                    costs[r * cols + c] = match (centre, seed) {
                        (None, Some(k)) => {
                            seed_cost(&obs[m], &seeds[*k].point_at(obs[m].time_us), p)
                        }
                        _ if cl.is_empty() => f64::INFINITY,
                        _ => pair_cost(obs, cl, centre.as_ref(), m, p),
                    };
                }
            }
            let gate_m = obs[members[0]].ray_gate_m(p);
            let assignment = hungarian::assign_with_miss(&costs, rows, cols, 2.0 * gate_m);
            let mut taken = vec![false; cols];
            for (r, a) in assignment.iter().enumerate() {
                if let Some(c) = *a {
                    if costs[r * cols + c].is_finite() {
                        taken[c] = true;
                        clusters[r].0.push(members[c]);
                        let rays: Vec<(Ray, f64)> = clusters[r]
                            .0
                            .iter()
                            .map(|&i| (obs[i].centre, obs[i].sigma_rad))
                            .collect();
                        clusters[r].1 = triangulate(&rays, p.min_angle_deg).map(|t| t.point_m);
                    }
                }
            }
            for (c, &m) in members.iter().enumerate() {
                if !taken[c] {
                    clusters.push((vec![m], None, None));
                }
            }
        }
        out.extend(
            clusters
                .into_iter()
                .filter(|(m, _, _)| !m.is_empty())
                .map(|(members, _, seed)| Cluster { members, seed }),
        );
    }
    out
}

/// Cost of explaining observation `o` by a track predicted at ground point `seed`: lateral
/// distance of the centre ray from the track's vertical axis, plus the ground-fix distance
/// (which carries the depth along the ray).
fn seed_cost(o: &Observation, seed: &Vector3<f64>, p: &AssocParams) -> f64 {
    let h = horizontal(o.centre.dir);
    let hn = h.norm();
    let v = horizontal(seed - o.centre.origin_m);
    let lateral = if hn < 1e-6 {
        v.norm()
    } else {
        let d = h / hn;
        if v.dot(&d) <= 0.0 {
            return f64::INFINITY;
        }
        (v - d * v.dot(&d)).norm()
    };
    if lateral > o.ray_gate_m(p) {
        return f64::INFINITY;
    }
    // A box a nearer object cut at the bottom says nothing about the depth along the ray;
    // for equipment neither does one the frame edge cut there.
    let foot = if o.footprint_from_width {
        o.foot_seen()
    } else {
        !o.foot_hidden
    };
    let ground = match o.ground_point(p).filter(|_| foot) {
        Some(g) => {
            let dist = horizontal(g - seed).norm();
            if dist > o.ground_gate_m(&g, SEED_GROUND_SIGMA_M) {
                return f64::INFINITY;
            }
            0.25 * dist
        }
        None => 0.0,
    };
    lateral + ground
}

/// Cost of adding observation `m` to a cluster; infinite when gated out.
fn pair_cost(
    obs: &[Observation],
    cluster: &[usize],
    centre: Option<&Vector3<f64>>,
    m: usize,
    p: &AssocParams,
) -> f64 {
    let o = &obs[m];
    // `reference_sigma_m`: 1σ of the cluster's ground point along this view.
    let ground_term = |g_cluster: Option<Vector3<f64>>, reference_sigma_m: f64| -> Option<f64> {
        if !o.on_ground || o.foot_hidden {
            // A box a nearer object cut at the bottom says nothing about where it stands.
            return Some(0.0);
        }
        match (g_cluster, o.ground_point(p)) {
            (Some(a), Some(b)) => {
                let g = horizontal(a - b).norm();
                (g <= o.ground_gate_m(&b, reference_sigma_m)).then_some(0.25 * g)
            }
            _ => Some(0.0),
        }
    };
    if let Some(c) = centre {
        if o.centre.along(c) <= 0.0 {
            return f64::INFINITY;
        }
        let d = o.centre.distance_to(c);
        if d > o.ray_gate_m(p) {
            return f64::INFINITY;
        }
        // A triangulated centre is placed to a decimetre or so.
        return ground_term(Some(p.on_ground(*c)), 0.1).map_or(f64::INFINITY, |g| d + g);
    }
    let a = &obs[cluster[0]];
    let (d, mid, ta, tb) = ray_ray(&a.centre, &o.centre);
    let sharp = angle_deg(&a.centre.dir, &o.centre.dir) < p.min_angle_deg;
    if !sharp {
        if ta <= 0.0 || tb <= 0.0 || d > o.ray_gate_m(p) {
            return f64::INFINITY;
        }
        let ground_z = p.ground_z_at(mid.x, mid.y);
        if o.on_ground && (mid.z < ground_z - 0.5 || mid.z > ground_z + 15.0) {
            return f64::INFINITY;
        }
    }
    let g = if !a.foot_hidden {
        let a_ground = a.ground_point(p);
        let a_sigma = a_ground.map_or(0.0, |g| ViewFrame::at(a, &g).range_sigma_m(a));
        ground_term(a_ground, a_sigma).unwrap_or(f64::INFINITY)
    } else {
        0.0
    };
    if sharp {
        // Nearly parallel rays cannot tell objects apart along the ray: rely on the ground.
        if !o.on_ground {
            return f64::INFINITY;
        }
        return g * 4.0;
    }
    d + g
}

/// Turns a cluster into a fix; `None` when nothing can be placed (e.g. one view of an object
/// that is not on the ground).
pub fn fix_cluster(obs: &[Observation], cluster: &Cluster, p: &AssocParams) -> Option<Fix> {
    let members: Vec<&Observation> = cluster.members.iter().map(|&i| &obs[i]).collect();
    let first = *members.first()?;
    // The class most views gave (ties: the first view's).
    let class = members
        .iter()
        .map(|o| &o.class)
        .max_by_key(|c| {
            (
                members.iter().filter(|o| &o.class == *c).count(),
                std::cmp::Reverse(members.iter().position(|o| &o.class == *c)),
            )
        })
        .unwrap_or(&first.class)
        .clone();
    let views = members.len() as u32;
    // A box the frame edge cut at a side has its centre and width off the object's: it
    // joins the cluster (and its class vote) but places nothing while two whole views do,
    // or, for a big object (a machine at the frame edge: its cut box's centre plane missed
    // by 1.6 m), while one whole view does.
    let whole: Vec<&Observation> = members
        .iter()
        .copied()
        .filter(|o| !o.cut.sideways())
        .collect();
    let big = first.footprint_radius_m >= BIG_OBJECT_RADIUS_M;
    let members = if whole.len() >= 2 || (big && whole.len() == 1) {
        whole
    } else {
        members
    };
    // Cut at the top or bottom, its top or foot is not the object's.
    let tops: Vec<&Observation> = members.iter().filter(|o| !o.cut.top).copied().collect();
    let feet: Vec<&Observation> = members.iter().filter(|o| o.foot_seen()).copied().collect();
    // No seen foot in two or more views that neither triangulate nor meet as an axis: the
    // ground points are occluders' edges; equipment keeps them (its inventory only confirms
    // along the rays), workers and machines place nothing. One view is left to the caller
    // (a tracked one gives its plane).
    if feet.is_empty() && members.len() >= 2 && !first.footprint_from_width {
        return None;
    }
    let feet = if feet.is_empty() {
        members.clone()
    } else {
        feet
    };
    let rays: Vec<(Ray, f64)> = members.iter().map(|o| (o.centre, o.sigma_rad)).collect();
    let triangulated = triangulate(&rays, p.min_angle_deg);
    if first.on_ground && members.len() >= 2 {
        if let Some((xy, cov_xy)) = axis_from_views(&members, p.min_angle_deg) {
            let c = triangulated
                .map(|t| t.point_m)
                .unwrap_or(p.on_ground(Vector3::new(xy.x, xy.y, 0.0)));
            let axis = Vector3::new(xy.x, xy.y, c.z);
            let radius = radius_from_widths(&members, &axis);
            let mut cov = Matrix3::zeros();
            cov.fixed_view_mut::<2, 2>(0, 0).copy_from(&cov_xy);
            cov[(2, 2)] = 0.05 * 0.05;
            return Some(Fix {
                class: class.clone(),
                point_m: p.on_ground(Vector3::new(xy.x, xy.y, 0.0)),
                centre_m: Some(axis),
                cov_m2: cov,
                views,
                triangulated: true,
                height_m: top_height_m(&tops, &axis, radius, p),
                radius_m: radius,
                members: cluster.members.clone(),
            });
        }
    }
    if let Some(t) = triangulated {
        let c = t.point_m;
        if first.on_ground {
            let radius = radius_from_widths(&members, &c);
            let height_m = top_height_m(&tops, &c, radius, p);
            let mut cov = t.cov_m2;
            cov[(2, 2)] = 0.05 * 0.05;
            for i in 0..2 {
                cov[(i, 2)] = 0.0;
                cov[(2, i)] = 0.0;
            }
            return Some(Fix {
                class: class.clone(),
                point_m: p.on_ground(c),
                centre_m: Some(c),
                cov_m2: cov,
                views,
                triangulated: true,
                height_m,
                radius_m: radius,
                members: cluster.members.clone(),
            });
        }
        return Some(Fix {
            class: class.clone(),
            point_m: c,
            centre_m: Some(c),
            cov_m2: t.cov_m2,
            views,
            triangulated: true,
            height_m: None,
            radius_m: None,
            members: cluster.members.clone(),
        });
    }
    if !first.on_ground {
        return None;
    }
    // Ground fixes, information-weighted (sharp multi-view intersections fall back here).
    let mut info = Matrix3::zeros();
    let mut b = Vector3::zeros();
    let mut any = false;
    for o in &feet {
        if let Some(g) = o.ground_point(p) {
            let Some(i) = single_view_cov(o, &g, o.depth_sigma_m(&g)).try_inverse() else {
                continue;
            };
            info += i;
            b += i * g;
            any = true;
        }
    }
    if !any {
        return None;
    }
    let cov = info.try_inverse()?;
    let point = p.on_ground(cov * b);
    Some(Fix {
        class,
        point_m: point,
        centre_m: None,
        cov_m2: cov,
        views,
        triangulated: false,
        height_m: None,
        radius_m: None,
        members: cluster.members.clone(),
    })
}

/// Horizontal half-extent of an upright object on the vertical axis through `axis_point`:
/// each view's box half-width (an angle) at that view's slant range to the axis, the smallest
/// over views (a long object seen broadside is wide in one view only; its footprint is no
/// smaller than its narrowest view).
fn radius_from_widths(members: &[&Observation], axis_point: &Vector3<f64>) -> Option<f64> {
    members
        .iter()
        .filter(|o| o.half_width_rad > 0.0)
        .map(|o| (axis_point - o.centre.origin_m).norm() * o.half_width_rad.tan())
        .filter(|r| r.is_finite())
        .min_by(f64::total_cmp)
}

/// Height above the ground of the object's top, averaged over views.
///
/// A box's top edge is the highest point of the object in the image, which is not on its
/// axis: seen from above (a mast over the equipment) it is the far edge of the top, from below
/// the near edge. Each view's top ray is therefore cut at the object's far (or near) side,
/// `radius_m` beyond (or before) the axis along the view; without a radius, at the axis (the
/// top ray then overstates a top seen from above by about `(H − h) · r / d`).
fn top_height_m(
    members: &[&Observation],
    axis_point: &Vector3<f64>,
    radius_m: Option<f64>,
    p: &AssocParams,
) -> Option<f64> {
    let ground = p.ground_z_at(axis_point.x, axis_point.y);
    let r = radius_m.unwrap_or(0.0).max(0.0);
    let heights: Vec<f64> = members
        .iter()
        .filter_map(|o| {
            let h = horizontal(o.top.dir);
            let hn = h.norm();
            if hn <= 1e-9 {
                return None;
            }
            let along = horizontal(axis_point - o.top.origin_m).dot(&h) / hn;
            let at = |d: f64| o.top.at(d / hn).z - ground;
            let cam_above_ground = o.top.origin_m.z - ground;
            // From above the top face: its far edge; if that top is above the camera, the near.
            let far = at(along + r);
            Some(if far <= cam_above_ground || along - r <= 0.0 {
                far
            } else {
                at(along - r)
            })
        })
        .filter(|h| h.is_finite() && *h > 0.0)
        .collect();
    (!heights.is_empty()).then(|| heights.iter().sum::<f64>() / heights.len() as f64)
}

/// Horizontal position of an upright object's axis from ≥ 2 views, with its covariance.
///
/// Each box-centre ray spans, with the vertical, a plane that holds the object's axis
/// whatever part of the object the box covers: a modal box of a half-hidden worker moves its
/// centre up the axis, not off it, and box-height noise does not enter. The planes'
/// information-weighted intersection (weights 1 / (horizontal range · σ)²) is the axis.
/// `None` when the views' azimuths are closer than `min_angle_deg` (at least 5°) or the
/// point falls behind a camera.
pub fn axis_from_views(
    members: &[&Observation],
    min_angle_deg: f64,
) -> Option<(Vector2<f64>, Matrix2<f64>)> {
    let lines: Vec<(Vector2<f64>, Vector2<f64>, f64)> = members
        .iter()
        .filter_map(|o| {
            let d = Vector2::new(o.centre.dir.x, o.centre.dir.y);
            let n = d.norm();
            (n > 1e-6).then(|| {
                (
                    Vector2::new(o.centre.origin_m.x, o.centre.origin_m.y),
                    d / n,
                    // Angular noise across the ray, seen in plan.
                    o.sigma_rad / n.max(0.2),
                )
            })
        })
        .collect();
    if lines.len() < 2 {
        return None;
    }
    let mut widest = 0.0f64;
    for i in 0..lines.len() {
        for j in i + 1..lines.len() {
            let c = lines[i].1.dot(&lines[j].1).abs().min(1.0);
            widest = widest.max(c.acos().to_degrees());
        }
    }
    if widest < min_angle_deg.max(5.0) {
        return None;
    }
    let solve = |ranges: Option<&[f64]>| -> Option<(Vector2<f64>, Matrix2<f64>)> {
        let mut a = Matrix2::zeros();
        let mut b = Vector2::zeros();
        for (i, (o, d, sigma)) in lines.iter().enumerate() {
            let normal = Vector2::new(-d.y, d.x);
            let s = (ranges.map_or(1.0, |r| r[i]) * sigma).max(1e-6);
            let info = normal * normal.transpose() / (s * s);
            a += info;
            b += info * o;
        }
        let cov = a.try_inverse()?;
        Some((cov * b, cov))
    };
    let (p0, _) = solve(None)?;
    let ranges: Vec<f64> = lines
        .iter()
        .map(|(o, d, _)| (p0 - o).dot(d).max(0.5))
        .collect();
    let (p, cov) = solve(Some(&ranges))?;
    if lines.iter().any(|(o, d, _)| (p - o).dot(d) <= 0.0) || !p.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some((p, cov))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One view from a 6 m mast at the origin of an upright object standing at `(x, y)`
    /// (box from the ground to 2 m).
    fn view_of(x: f64, y: f64) -> Observation {
        let cam = Vector3::new(0.0, 0.0, 6.0);
        let ray = |z: f64| Ray {
            origin_m: cam,
            dir: (Vector3::new(x, y, z) - cam).normalize(),
        };
        Observation {
            view: 0,
            time_us: 0,
            class: "breaker".into(),
            group: "breaker".into(),
            on_ground: true,
            centre: ray(1.0),
            foot: ray(0.0),
            top: ray(2.0),
            sigma_rad: 0.0016,
            footprint_radius_m: 0.5,
            half_width_rad: 0.01,
            score: 0.9,
            cut: BorderContact::default(),
            foot_hidden: false,
            footprint_from_width: true,
        }
    }

    #[test]
    fn a_single_view_ground_fix_has_a_sane_covariance() {
        let obs = [view_of(20.0, 5.0)];
        let cluster = Cluster {
            members: vec![0],
            seed: None,
        };
        let fix = fix_cluster(&obs, &cluster, &AssocParams::default()).expect("a ground fix");
        let xy = fix.cov_m2.fixed_view::<2, 2>(0, 0).into_owned();
        let eig = xy.symmetric_eigen().eigenvalues;
        let (small, large) = (eig.min().sqrt(), eig.max().sqrt());
        // Across the view: the ray's noise at ~21 m (3-4 cm); along it, a range error of at
        // least 0.3 m (a box bottom is a weak range), never zero and never kilometres.
        assert!((0.02..0.1).contains(&small), "across {small}");
        assert!((0.3..1.0).contains(&large), "along {large}");
        // The near edge is pushed back by the box's half-width at the range, ~0.2 m here.
        let range = fix.point_m.xy().norm();
        let edge = Vector2::<f64>::new(20.0, 5.0).norm();
        assert!((range - edge - 0.21).abs() < 0.03, "{range} vs {edge}");
    }

    #[test]
    fn an_equipment_push_doubt_scales_with_the_push_and_the_cap() {
        let mut o = view_of(20.0, 5.0);
        // A breaker's box: 0.2 m half-width at 20 m, the floor of 0.1 m σ.
        let (push, sigma) = o.footprint_push_m(20.0);
        assert!(
            (push - 0.2).abs() < 0.01 && (sigma - 0.1).abs() < 1e-9,
            "{push} {sigma}"
        );
        // A transformer broadside, 1.3 m: 0.39 m.
        o.half_width_rad = (1.3f64 / 20.0).atan();
        let (push, sigma) = o.footprint_push_m(20.0);
        assert!(
            (push - 1.3).abs() < 1e-6 && (sigma - 0.39).abs() < 1e-6,
            "{push} {sigma}"
        );
        // Wider than the cap (2.8 m): the push stops at 1.5 m, its doubt holds the rest.
        o.half_width_rad = (2.8f64 / 20.0).atan();
        let (push, sigma) = o.footprint_push_m(20.0);
        assert!((push - 1.5).abs() < 1e-9, "{push}");
        assert!((sigma - 0.84f64.hypot(1.3)).abs() < 1e-6, "{sigma}");
        // Workers keep their kind's constant push.
        o.footprint_from_width = false;
        assert_eq!(o.footprint_push_m(20.0), (0.5, 0.15));
    }

    #[test]
    fn a_tracked_item_gates_its_views_by_their_spread_not_a_metre_and_range() {
        let p = AssocParams::default();
        let o = view_of(20.0, 5.0);
        let g = o.ground_point(&p).expect("a ground point");
        let along = horizontal(o.centre.dir).normalize();
        // A track 0.5 m behind the view's ground point joins; one 2 m behind (the next item
        // of a row seen end-on) does not, though 1 m + 5 % of range + 2 footprints held it.
        assert!(seed_cost(&o, &(g + along * 0.5), &p).is_finite());
        assert!(seed_cost(&o, &(g + along * 2.0), &p).is_infinite());
        let mut worker = o.clone();
        worker.footprint_from_width = false;
        assert!(seed_cost(&worker, &(g + along * 2.0), &p).is_finite());
        // A box the frame edge cut at the bottom has no range: only its bearing counts.
        let mut cut = o.clone();
        cut.cut.bottom = true;
        assert!(seed_cost(&cut, &(g + along * 2.0), &p).is_finite());
    }

    #[test]
    fn a_hidden_foot_places_nothing_and_feet_off_the_point_are_told() {
        let mut hidden = view_of(20.0, 5.0);
        hidden.foot_hidden = true;
        assert!(!hidden.foot_seen());
        let obs = [view_of(20.0, 5.0), hidden];
        let offsets = foot_offsets(
            &obs,
            &[0, 1],
            &Vector3::new(21.0, 5.25, 0.0),
            &AssocParams::default(),
        );
        assert_eq!(offsets.len(), 1, "the hidden foot is left out");
        let (d, sigma) = offsets[0];
        // The seen foot (pushed back to ~20.8 m along the view) is ~0.85 m short of a point
        // 1.03 m beyond the near edge.
        assert!(d < -0.6 && d > -1.0, "{d}");
        assert!(sigma >= 0.3, "{sigma}");
    }
}
