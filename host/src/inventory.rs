//! Static equipment inventory: fixes per object collected over time, a robust position per
//! object by S2 Algorithm 3.1 (altitude bounds, then an iterative z-score filter, Eq. 3.3) on
//! information-weighted fixes, export as CSV in the site frame and as GeoJSON in WGS84.
//!
//! Neighbours are never merged by a fixed radius: a fix joins the object whose gate holds it,
//! the gate being the larger of the fix's own uncertainty (3σ) and the object's footprint
//! radius (from its boxes' widths), and never more than half the way to the nearest other
//! object of the class. Two objects are one only when they are closer than their footprints
//! allow (two real objects cannot overlap). Ids are kept across restarts
//! ([`Inventory::restore`]) and items no camera fixes any more are marked removed.

use crate::snapshot::{InventoryItem, ItemEvidence};
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

mod hull;

/// Fixes kept per object (oldest dropped first).
const MAX_FIXES: usize = 512;
/// Fixes an object needs before it is reported (one stray pairing is not an object).
const MIN_FIXES: u32 = 5;
/// Smallest gate, metres: triangulated fixes of a small object are centimetres apart.
const MIN_GATE_M: f64 = 0.15;
/// Largest gate, metres (a transformer's footprint).
const MAX_GATE_M: f64 = 1.5;
/// Footprint radius assumed before any box width was measured, metres.
const DEFAULT_RADIUS_M: f64 = 0.3;
/// Fix instants kept per item: two items fixed in one frame set are two objects.
const KEPT_SETS: usize = 32;
/// An item never reported is forgotten after this long without a fix, µs (strays).
const UNREPORTED_TTL_US: u64 = 300_000_000;
/// Fixes of its class per item of the class, since an item was last fixed, before it may be
/// marked removed: the cameras kept seeing its neighbours and not it.
const REMOVAL_EVIDENCE_PER_ITEM: u64 = 20;
/// Single-view bearings kept per item.
const KEPT_BEARINGS: usize = 8;
/// Horizontal 1σ assumed for a fix that states none, metres.
const DEFAULT_SIGMA_M: f64 = 0.3;

/// A view's ray: origin and unit direction, site frame.
type Ray = (Vector3<f64>, Vector3<f64>);

/// One fix of a static object, as fusion makes it.
#[derive(Debug, Clone, PartialEq)]
pub struct EquipmentFix {
    pub time_us: u64,
    pub class: String,
    /// Ground point under the object's axis, site frame.
    pub point_m: Vector3<f64>,
    /// Top above the ground, when the views gave one.
    pub height_m: Option<f64>,
    /// Horizontal 1σ of `point_m`, metres.
    pub sigma_m: f64,
    /// Horizontal half-extent from the boxes' widths, metres.
    pub radius_m: Option<f64>,
    /// The box-centre ray of every view in the fix (origin, unit direction), site frame.
    pub bearings: Vec<(Vector3<f64>, Vector3<f64>)>,
    /// Whether `point_m` stands on a seen ground point (views that intersect, or a box bottom
    /// that is the object's foot). A view whose box a nearer object or the frame edge cut at
    /// the bottom has no range: its fix can only confirm a known item along its bearing.
    pub ground_seen: bool,
    /// For a fix of views that intersect: the median over its seen feet of how far each
    /// view's own ground fix lies from `point_m` along the view, in that fix's σ
    /// ([`crate::fusion::associate::foot_offsets`]). A pairing of neighbours whose rays
    /// happen to cross has its feet metres off; the object's own views agree.
    pub foot_z: Option<f64>,
    /// Horizontal covariance of `point_m`, m² (a two-view fix is sharp across one view and
    /// long along the other); `None`: `sigma_m²` in every direction.
    pub cov_xy: Option<Matrix2<f64>>,
    /// Each view's seen foot: where that view's own box bottom puts the object.
    pub feet: Vec<FootView>,
    /// Each view's top edge at the object's axis, for the height fit over views.
    pub tops: Vec<TopView>,
    /// Views that intersect, none with a seen foot (every box ends on a nearer one): nothing
    /// on the ground says an object stands where their rays cross.
    pub footless: bool,
    /// Each fixed camera's box of the object, for the footprint fit ([`BoxView`]).
    pub boxes: Vec<BoxView>,
}

/// One view's seen foot in a fix: its single-view ground fix (box bottom pushed back to the
/// axis), the view's horizontal direction and that ground fix's 1σ along it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FootView {
    /// Index into [`EquipmentFix::bearings`].
    pub bearing: usize,
    pub ground_m: Vector3<f64>,
    /// Unit horizontal direction of the view (camera to object).
    pub along: Vector3<f64>,
    /// 1σ of `ground_m` along the view (range and footprint push), metres.
    pub sigma_m: f64,
    /// Horizontal range over the camera's height above the foot: a ground or plinth height
    /// error `δ` moves this foot `δ · range_per_height` along the view.
    pub range_per_height: f64,
}

/// One view's top edge in a fix: the box's top ray, as its height above the ground where it
/// passes the object's axis and its drop per metre beyond the axis along the view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TopView {
    /// The camera, site frame (views of one camera share their geometry).
    pub origin_m: Vector3<f64>,
    /// Unit horizontal direction of the view (camera to object).
    pub along: Vector3<f64>,
    /// Height above the ground of the top ray over the axis, metres.
    pub at_axis_m: f64,
    /// Metres the ray descends per metre beyond the axis (positive looking down).
    pub slope: f64,
    /// Half-extent of the object from the fix's box widths, metres.
    pub radius_m: f64,
}

/// Above this half-extent the feet of an item are not tested (metres): a transformer seen
/// corner-on has its near corner 1.6 m from its axis, more than a box's half-width says, so
/// its single views' feet land off its axis by their push's error, not by a pairing.
const BIG_ITEM_RADIUS_M: f64 = 0.7;

/// 1σ prior of an object's own ground offset `δ`, metres: a plinth its boxes do not show
/// (real plinths are 0.2–0.5 m) or an error of the surveyed ground under it. It moves each
/// view's foot along that view by `δ · range / height`, all away from (or all towards)
/// their cameras: at range/height 5 a 0.3 m plinth puts every foot 1.5 m beyond the item,
/// at the neighbour behind it in a 1.5 m row.
const GROUND_OFFSET_SIGMA_M: f64 = 0.3;
/// 1σ of the offset below the surveyed ground, metres: only the survey's error (equipment
/// stands on plinths, not in pits). Feet all in front of a point (towards their cameras)
/// are a pairing of the items in front of it far more often than a sunken object.
const GROUND_SINK_SIGMA_M: f64 = 0.1;

/// The prior σ of the ground offset given the sums `Σ aᵢ oᵢ / σᵢ²` and `Σ aᵢ² / σᵢ²`:
/// [`GROUND_OFFSET_SIGMA_M`] when the feet lie beyond the point (raised),
/// [`GROUND_SINK_SIGMA_M`] when they lie in front of it. The estimate itself never goes
/// below `−GROUND_SINK_SIGMA_M` ([`ground_offset_m`]): many feet of a pairing of the items
/// in front of a point would otherwise outweigh any prior and read as a pit.
fn offset_prior_sigma(ao: f64) -> f64 {
    if ao >= 0.0 {
        GROUND_OFFSET_SIGMA_M
    } else {
        GROUND_SINK_SIGMA_M
    }
}

/// Seen feet a fix needs for its own ground offset to be estimated from them
/// ([`ground_offset_m`]); with two, a plinth and a pairing of the two items behind the
/// fix fit equally well.
const MIN_FEET_FOR_OFFSET: usize = 3;

/// The ground offset `δ` (metres, positive: the feet beyond the point, as on a plinth) that
/// best explains how `feet` lie along their views about `point_m`, under the prior
/// [`offset_prior_sigma`]: `Σ aᵢ oᵢ / σᵢ² ÷ (1/σ_δ² + Σ aᵢ² / σᵢ²)`, `oᵢ` a foot's offset
/// along its view, `aᵢ` its range over the camera's height. 0 without feet.
/// The highest plinth an item's ground offset may explain, metres: beyond it, feet lying
/// uniformly beyond a point are the items behind an empty slot of a bay, not a plinth
/// (review of the plinth change).
const MAX_PLINTH_M: f64 = 0.5;

pub fn ground_offset_m<'a>(
    point_m: &Vector3<f64>,
    feet: impl IntoIterator<Item = &'a FootView>,
) -> f64 {
    let (mut ao, mut aa) = (0.0, 0.0);
    for f in feet {
        let off = f.along.xy().dot(&(f.ground_m - point_m).xy());
        let inv = 1.0 / f.sigma_m.max(1e-3).powi(2);
        let a = f.range_per_height.max(0.0);
        if off.is_finite() && a.is_finite() {
            ao += a * off * inv;
            aa += a * a * inv;
        }
    }
    let d = ao / (1.0 / offset_prior_sigma(ao).powi(2) + aa);
    if d.is_finite() {
        d.clamp(-GROUND_SINK_SIGMA_M, MAX_PLINTH_M)
    } else {
        0.0
    }
}

/// How far the seen feet of a fix of intersecting views disagree with its point `point_m`,
/// in σ: the root mean square of the feet's offsets along their views, whitened by their
/// own σ together with one ground-height error that all of them share
/// ([`offset_prior_sigma`]: wide raised, narrow sunk), i.e. `√(dᵀ Σ⁻¹ d / n)` with `Σ = diag(σᵢ²) + σ_δ² · a aᵀ`,
/// `aᵢ` the foot's range over the camera's height. Feet that agree with each other up to such
/// a shared shift pass; feet each at a different neighbour do not. `None` without a seen
/// foot, or for an object wider than [`BIG_ITEM_RADIUS_M`] (`radius_m`).
pub fn feet_disagreement_z(
    point_m: &Vector3<f64>,
    feet: &[FootView],
    radius_m: Option<f64>,
) -> Option<f64> {
    if feet.is_empty() || radius_m.is_some_and(|r| r > BIG_ITEM_RADIUS_M) {
        return None;
    }
    // Σ⁻¹ by Sherman–Morrison: D⁻¹ − D⁻¹ a aᵀ D⁻¹ σ_δ² / (1 + σ_δ² aᵀ D⁻¹ a).
    let (mut dd, mut ad, mut aa) = (0.0, 0.0, 0.0);
    for f in feet {
        let d = f.ground_m - point_m;
        let off = f.along.x * d.x + f.along.y * d.y;
        let inv = 1.0 / f.sigma_m.max(1e-3).powi(2);
        let a = f.range_per_height.max(0.0);
        dd += off * off * inv;
        ad += a * off * inv;
        aa += a * a * inv;
    }
    let s2 = offset_prior_sigma(ad).powi(2);
    let chi2 = dd - ad * ad * s2 / (1.0 + s2 * aa);
    // A NaN (a non-finite foot) is no agreement: `f64::max` would have made it 0.
    if !chi2.is_finite() {
        return Some(f64::NAN);
    }
    Some((chi2.max(0.0) / feet.len() as f64).sqrt())
}

/// A fix whose feet disagree by more than this ([`feet_disagreement_z`]) is likely a pairing
/// of neighbours whose rays cross where nothing stands: it moves nothing. Measured on the
/// yard and four variants (seeds 20, 33, 57, 71; this VM): 0.2–0.7 % of the fixes within
/// 0.3 m of an object exceed it, 45–59 % of those 0.5 m or more from every object do.
const MAX_FOOT_Z: f64 = 1.25;
/// An item whose fixes' feet disagreed this many times more often than they agreed (and at
/// least [`MIN_FIXES`] times) is a ghost: a true object's disagree only by noise and bias.
const GHOST_DISAGREE_RATIO: u32 = 3;
/// Fixes standing on a seen foot an item needs before it is reported: a back row seen only
/// with hidden feet (every box ends on a nearer one) has rays that cross where two far views
/// of different objects happen to meet (the yard, seed 20: an item 3.6 m beyond the bay,
/// 1.73 m tall among 2.2 m breakers).
const MIN_FOOTED: u32 = 2;
/// An item placed by fewer fixes than this share of the median of its class's anchored
/// items (each counted as a share of its class's fixes since it first appeared) is not
/// reported: a ghost where neighbours' rays cross is placed in the first
/// seconds, before its neighbours are known, and then no more (every later fix there is a
/// ghost, ambiguous or a confirmation of a neighbour), while real items keep being fixed.
/// Measured over 20 yard runs (seeds 20, 33, 57, 71, 88; 30 s): every real item had at least
/// 37 kept fixes (class medians above 100), 22 of the 32 false items fewer than 24.
const SUPPORT_SHARE: f64 = 0.2;
/// An anchored item more than this share of whose placing fixes were single views is
/// tested as a shadow too ([`Inventory::is_shadow`]): one made in the first second by a far
/// view of a breaker whose base a nearer one hid (its ground fix 5.6 m behind it) and then fed
/// by that view all run long. Measured on five yard runs: real items at most 0.69 (each with
/// 44 or more fixes of several views), that one 0.84 (5).
const SHADOW_SINGLE_SHARE: f64 = 0.75;
/// A fix's ambiguity test: anchored items within this Mahalanobis distance of it (fix and
/// item covariance combined) are candidates.
const AMBIGUOUS_MAHALANOBIS: f64 = 3.0;

/// Seen feet kept per item for the re-test against items anchored after them.
const KEPT_FEET: usize = 48;
/// A foot stands at another item rather than at the fix when it is nearer that item, along
/// its view, by more than this share of its own 1σ. Measured on the yard and two variants
/// with the true objects as the items: no fix within 0.3 m of an object had most of its
/// feet elsewhere (of 8 200), about half of those 0.5 m or more from every object did.
const ELSEWHERE_MARGIN_SIGMA: f64 = 0.5;

/// Top edges kept per item for its height fit.
const MAX_TOPS: usize = 1024;
/// Top edges (and distinct cameras) the peaked-top fit needs.
const MIN_TOPS_FOR_PEAK: usize = 20;
/// The peaked-top model is taken when its residual is below this share of the flat one's.
/// Measured over the yard and four variants (95 flat-topped items of five classes, this VM):
/// the ratio was 0.79–0.98 for every transformer and at least 0.57 for any item (a breaker,
/// where the two models differ by 5 cm); calm's transformer with its bushing 0.6 m off
/// its axis: 0.55.
const PEAK_RESIDUAL_RATIO: f64 = 0.7;

/// Largest distance behind a single view's ground fix at which a known item may still
/// explain it, beyond the item's radius, metres (its range error; the hidden-base case puts
/// the item in front of the fix, never far behind it).
const EXPLAIN_BEHIND_M: f64 = 0.3;

/// A single view's bearing kept by an item: the box-centre ray and how far in front of the
/// item its ground fix may fall (the fix's own 2σ), metres.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Bearing {
    origin: Vector3<f64>,
    dir: Vector3<f64>,
    margin_m: f64,
}

/// One object being inventoried.
#[derive(Debug, Clone)]
struct Entry {
    id: u64,
    class: String,
    fixes: Vec<Vector3<f64>>,
    /// Information weight (1 / σ²) of each fix, parallel to `fixes`.
    weights: Vec<f64>,
    heights: Vec<f64>,
    /// Top edges of its views (at most [`MAX_TOPS`]), for [`height_from_tops`].
    tops: Vec<TopView>,
    /// Seen feet of its latest fixes of intersecting views with their bearings (at most
    /// [`KEPT_FEET`]): re-tested against items anchored later ([`Inventory::feet_elsewhere`]).
    feet_log: Vec<(Ray, FootView)>,
    radii: Vec<f64>,
    fixes_total: u32,
    robust: Vector3<f64>,
    kept: u32,
    spread_m: f64,
    sigma_m: f64,
    first_seen_us: u64,
    last_seen_us: u64,
    removed_us: Option<u64>,
    /// What a restart brought back: position, its information weight, height, radius.
    prior: Option<Prior>,
    /// Bearings of its latest single-view fixes (at most [`KEPT_BEARINGS`]): an item only
    /// single views placed may be the shadow of a known item along them.
    bearings: Vec<Bearing>,
    /// Median radius of its fixes (or the prior's), capped at [`MAX_GATE_M`], metres.
    radius_cache: f64,
    /// Frame-set instants of its latest fixes (at most [`KEPT_SETS`]).
    sets: Vec<u64>,
    /// The class's fix counter when this item was last fixed.
    class_fixes_at_seen: u64,
    /// Fixes of intersecting views whose feet agreed with them, and those whose feet did
    /// not ([`MAX_FOOT_Z`]); see [`GHOST_DISAGREE_RATIO`].
    feet_agree: u32,
    feet_disagree: u32,
    /// Fixes it took that stand on a seen foot (anything but `footless` pairings): an item
    /// none of whose views ever saw its foot is where two far views' rays cross, not an
    /// object ([`MIN_FOOTED`]).
    footed: u32,
    /// Fixes that placed it (moved its position), merged ones included ([`SUPPORT_SHARE`]).
    placed: u32,
    /// The class's fix counter at its first placing fix: `placed` is judged against the
    /// class's fixes since then (a rate), not against items placed for months before it
    /// was installed.
    class_fixes_at_first: Option<u64>,
    /// Brought back from the store (a host restart): kept, reported or not, so its id
    /// survives until fresh fixes confirm it (an unconfirmed row must not be forgotten as a
    /// stray five minutes after a restart and come back under a new id).
    restored: bool,
    /// Of those, fixes of two or more views.
    multi_placed: u32,
    /// Placements weighted by `exp(−age / SUPPORT_WINDOW_FIXES)` (age in class fixes) as
    /// of the class counter `placed_stamp` ([`Entry::placed_rate`]).
    placed_ew: f64,
    placed_stamp: u64,
    /// Reported but held back by the export's filters (support, shadow, feet at other
    /// items) when they were last evaluated ([`Inventory::refresh_hidden`]): such an item
    /// is no anchor, so a hidden ghost neither explains nor gates its neighbours.
    hidden: bool,
    /// Evaluations in a row that disagreed with `hidden` ([`HIDDEN_HYSTERESIS`]).
    hidden_votes: u8,
    /// `hidden` was last evaluated while it was reported: the export then shows it by that
    /// flag (with hysteresis), not by a fresh evaluation of the filters.
    hidden_judged: bool,
    /// Its ground offset from its logged feet ([`ground_offset_m`]), metres, refreshed with
    /// its position: a plinth moves every foot of it alike, and the foot tests compare feet
    /// with that shift taken out.
    ground_offset_m: f64,
    /// Per camera, the box edges of its placing fixes ([`fit_footprint`]).
    cameras: Vec<CameraEdges>,
    /// Box views added since the last fit ([`FIT_EVERY_BOXES`]).
    boxes_since_fit: u32,
    /// The latest accepted footprint fit: where the item is reported.
    footprint: Option<Footprint>,
    /// The centre of its visual hull ([`hull::hull_centre`], wide items only) and the
    /// cameras it used: where it is reported when no footprint fit holds.
    hull_centre: Option<(Vector2<f64>, usize)>,
}

#[derive(Debug, Clone)]
struct Prior {
    position: Vector3<f64>,
    weight: f64,
    height_m: Option<f64>,
    height_sigma_m: Option<f64>,
    radius_m: Option<f64>,
    fixes_kept: u32,
    /// Its stored ground offset: it stands until the feet log holds
    /// [`RESTORED_OFFSET_FEET`] feet again (a plinth item seen by two views, judged with
    /// δ = 0 after a restart, had every fix rejected by its feet and was marked removed).
    ground_offset_m: Option<f64>,
}

/// Feet an item restored with a ground offset logs before its own estimate replaces it.
const RESTORED_OFFSET_FEET: usize = KEPT_FEET / 2;

impl Entry {
    fn radius_m(&self) -> f64 {
        self.radius_cache
    }

    fn refresh_radius(&mut self) {
        self.radius_cache = median(&self.radii)
            .or(self.prior.as_ref().and_then(|p| p.radius_m))
            .unwrap_or(DEFAULT_RADIUS_M)
            .clamp(0.05, MAX_GATE_M);
    }

    /// Top above the ground for the ray test of [`Inventory::explaining`], metres.
    fn top_m(&self) -> f64 {
        median(&self.heights)
            .or(self.prior.as_ref().and_then(|p| p.height_m))
            .unwrap_or(3.0)
    }

    fn new(id: u64, class: &str, at: Vector3<f64>, sigma_m: f64, time_us: u64) -> Self {
        Self {
            id,
            class: class.to_string(),
            fixes: Vec::new(),
            weights: Vec::new(),
            heights: Vec::new(),
            tops: Vec::new(),
            feet_log: Vec::new(),
            radii: Vec::new(),
            fixes_total: 0,
            robust: at,
            kept: 0,
            spread_m: 0.0,
            sigma_m,
            first_seen_us: time_us,
            last_seen_us: time_us,
            removed_us: None,
            prior: None,
            bearings: Vec::new(),
            radius_cache: DEFAULT_RADIUS_M,
            sets: Vec::new(),
            class_fixes_at_seen: 0,
            feet_agree: 0,
            feet_disagree: 0,
            footed: 0,
            placed: 0,
            class_fixes_at_first: None,
            restored: false,
            multi_placed: 0,
            placed_ew: 0.0,
            placed_stamp: 0,
            hidden: false,
            hidden_votes: 0,
            hidden_judged: false,
            ground_offset_m: 0.0,
            cameras: Vec::new(),
            boxes_since_fit: 0,
            footprint: None,
            hull_centre: None,
        }
    }

    /// Where the item is reported: its footprint fit's centre when one holds (off by
    /// default), else its hull centre when one holds, else the robust mean of its axis
    /// fixes (all on the ground under the item).
    fn position(&self) -> Vector3<f64> {
        match (&self.footprint, &self.hull_centre) {
            (Some(f), _) => Vector3::new(f.centre_m[0], f.centre_m[1], self.robust.z),
            (None, Some((c, _))) => Vector3::new(c.x, c.y, self.robust.z),
            (None, None) => self.robust,
        }
    }

    /// Re-estimates the centre of a wide item (radius over [`BIG_ITEM_RADIUS_M`]) from its
    /// kept side edges ([`hull::hull_centre`]: base at the ground plus `δ`, the traces at
    /// its flat top) and keeps it if it stands within the item's footprint of its axis
    /// fixes. An estimate from fewer cameras does not replace one from more while that one
    /// still stands within the footprint (a static item; a worker or a truck covering a
    /// camera's side for a while left a 3-camera hull 12 cm off the 4-camera one). Without
    /// any (edges covered or cut, too few cameras) the item is reported at its robust
    /// axis. A narrow item's box-centre rays are within a centimetre of its axis
    /// (a breaker 0.8 × 0.5 m: 0.6 cm noise-free), and in a dense row its edges are the
    /// ones neighbours cut.
    fn refresh_hull_centre(&mut self) {
        let r = self.radius_m();
        let near = |c: &Vector2<f64>| (c - self.robust.xy()).norm() <= r;
        let fresh = if r > BIG_ITEM_RADIUS_M {
            hull::hull_centre(
                &self.cameras,
                self.robust.z + self.ground_offset_m,
                self.robust.z + self.top_m().max(self.ground_offset_m + 0.3),
                self.robust.xy(),
                2.0 * r + 1.0,
            )
            .filter(|(c, _)| near(c))
        } else {
            None
        };
        let kept = self
            .hull_centre
            .filter(|(c, n)| r > BIG_ITEM_RADIUS_M && near(c) && fresh.is_none_or(|f| f.1 < *n));
        self.hull_centre = kept.or(fresh);
        if debug_fits() {
            if let Some((c, _)) = &self.hull_centre {
                eprintln!(
                    "EQHULL id={} class={} robust=[{:.3},{:.3}] hull=[{:.3},{:.3}] r={r:.2} top={:.2}",
                    self.id, self.class, self.robust.x, self.robust.y, c.x, c.y, self.top_m()
                );
            }
        }
    }

    /// Its placements per fix of its class over the support window, at class counter
    /// `now`: the windowed placements over the window's share of the class's fixes since
    /// its first placing fix (`W·(1 − e^(−N/W))`; for N ≪ W, placed / N).
    fn placed_rate(&self, now: u64, w: f64) -> f64 {
        let since = now
            .saturating_sub(self.class_fixes_at_first.unwrap_or(0))
            .max(1) as f64;
        let age = now.saturating_sub(self.placed_stamp) as f64;
        self.placed_ew * (-age / w).exp() / (w * (1.0 - (-since / w).exp())).max(1.0)
    }

    /// Counts one placement at class counter `now` in the windowed rate.
    fn count_placed(&mut self, now: u64, w: f64) {
        let age = now.saturating_sub(self.placed_stamp) as f64;
        self.placed_ew = self.placed_ew * (-age / w).exp() + 1.0;
        self.placed_stamp = now;
    }

    /// Re-fits its footprint ([`fit_footprint`]) and keeps the fit if it explains the edges
    /// ([`MAX_FIT_RMS`]), stands within the item's footprint of its axis fixes, and left out
    /// at most one side edge a camera saw often enough as covered: in a dense row (a bay of breakers
    /// 1.5 m apart) the edges left are few and a missed neighbour still cuts some of them
    /// (yard: breakers 3.3 → 4.4–4.9 cm with such fits), while an item whose sides every
    /// camera sees clear (calm's transformer, a line of insulators) is placed better by its
    /// fit than by its box-centre rays.
    fn refit_footprint(&mut self, class_size_m: Option<[f64; 2]>) {
        let r = self.radius_m();
        self.footprint = fit_footprint(
            &self.cameras,
            self.robust.z + self.ground_offset_m,
            [self.robust.x, self.robust.y],
            r,
            (self.top_m() - self.ground_offset_m).max(0.3),
            class_size_m,
        )
        .filter(|f| {
            let d = (Vector2::new(f.centre_m[0], f.centre_m[1]) - self.robust.xy()).norm();
            if debug_fits() {
                eprintln!(
                    "EQFP id={} class={} robust=[{:.3},{:.3}] fit=[{:.3},{:.3}] yaw={:.0} size=[{:.2},{:.2}] h={:.2} rms={:.2} cams={} d={:.3} covered={}",
                    self.id, self.class, self.robust.x, self.robust.y, f.centre_m[0], f.centre_m[1],
                    f.yaw_rad.to_degrees(), f.size_m[0], f.size_m[1], f.height_m, f.rms, f.cameras, d,
                    f.covered_sides
                );
            }
            f.rms <= MAX_FIT_RMS && d <= r.max(0.3) && f.covered_sides <= MAX_COVERED_SIDES
        });
    }

    /// Enough fixes, and not mostly fixes whose feet disagree (a ghost of crossing rays).
    /// A restored item is judged by its stored counters and the fixes since: a ghost
    /// written while it looked real does not come back exempt.
    fn reported(&self) -> bool {
        self.fixes_total >= MIN_FIXES && self.footed >= MIN_FOOTED && !self.mostly_disagreeing()
    }

    /// Its counters, for the store ([`Inventory::restore`] continues them).
    fn evidence(&self) -> ItemEvidence {
        ItemEvidence {
            placed: self.placed,
            multi_placed: self.multi_placed,
            footed: self.footed,
            feet_agree: self.feet_agree,
            feet_disagree: self.feet_disagree,
            class_fixes_at_first: self.class_fixes_at_first,
            class_fixes_at_seen: self.class_fixes_at_seen,
            // Stored only when its feet gave it (an empty log's 0 would, restored, beat a
            // later fix's own offset from its feet).
            ground_offset_m: (self.feet_log.len() >= MIN_FEET_FOR_OFFSET
                || self
                    .prior
                    .as_ref()
                    .is_some_and(|p| p.ground_offset_m.is_some()))
            .then_some(self.ground_offset_m),
        }
    }

    /// Its fixes' feet put the object elsewhere far more often than here.
    fn mostly_disagreeing(&self) -> bool {
        self.feet_disagree >= MIN_FIXES
            && self.feet_disagree > GHOST_DISAGREE_RATIO.saturating_mul(self.feet_agree)
    }

    /// Placed by views that intersect (a height needs ≥ 2 views; a restored item had one)
    /// and not marked removed: such an item can explain what a single bearing sees.
    fn anchored(&self) -> bool {
        self.reported()
            && !self.hidden
            && self.removed_us.is_none()
            && (!self.heights.is_empty()
                || self.prior.as_ref().is_some_and(|p| p.height_m.is_some()))
    }

    /// Recomputes the robust position from the fixes (and the prior).
    fn update(&mut self, z_bounds_m: [f64; 2], z_max: f64) {
        let Some(r) = robust_weighted(&self.fixes, &self.weights, z_bounds_m, z_max) else {
            return;
        };
        let (mut p, mut w) = (r.mean * r.weight, r.weight);
        if let Some(prior) = &self.prior {
            p += prior.position * prior.weight;
            w += prior.weight;
        }
        if w > 0.0 {
            self.robust = p / w;
        }
        self.ground_offset_m = match self.prior.as_ref().and_then(|p| p.ground_offset_m) {
            Some(d) if self.feet_log.len() < RESTORED_OFFSET_FEET => d,
            _ => ground_offset_m(&self.robust, self.feet_log.iter().map(|(_, f)| f)),
        };
        self.kept = r.kept as u32;
        self.spread_m = r.spread_m;
        self.sigma_m = r.sigma_m;
    }
}

fn median(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    Some(s[s.len() / 2])
}

/// An item's height and its 1σ from its views' top edges, given its flat-top reading `flat`
/// (the median over fixes of each view's top ray cut at the far edge, and its σ).
///
/// A box's top edge grazes the object's highest point as that view sees it. A flat top is
/// grazed at its far edge, `r` beyond the axis: then every view's ray at `r` is at the top
/// (the flat model, `hᵢ − kᵢ r = H`, `hᵢ` the ray's height over the axis, `kᵢ` its drop per
/// metre). A peak (a bushing, an insulator cap) is one point `o` off the axis that every
/// view grazes: `hᵢ = H + kᵢ (uᵢ · o)` (`uᵢ` the view's direction), which the flat model
/// reads low by `kᵢ (r − uᵢ · o)` — differently from each side. The peak is fitted by least
/// squares over all kept top edges (with a 1σ = `r` prior on `o`, one 3σ trim) and taken
/// when it explains the views clearly better than a flat top does
/// ([`PEAK_RESIDUAL_RATIO`]) and stands higher, with views from three cameras at least.
fn height_from_tops(tops: &[TopView], flat: (f64, f64)) -> (f64, f64) {
    let mut cams: Vec<(i64, i64)> = tops
        .iter()
        .map(|t| {
            (
                (t.origin_m.x * 2.0).round() as i64,
                (t.origin_m.y * 2.0).round() as i64,
            )
        })
        .collect();
    cams.sort_unstable();
    cams.dedup();
    if tops.len() < MIN_TOPS_FOR_PEAK || cams.len() < 3 {
        return flat;
    }
    let n = tops.len() as f64;
    let flat_of = |t: &TopView| t.at_axis_m - t.slope * t.radius_m;
    let flat_mean = tops.iter().map(flat_of).sum::<f64>() / n;
    let rms_about = |keep: &dyn Fn(f64) -> bool| {
        let d: Vec<f64> = tops
            .iter()
            .map(|t| flat_of(t) - flat_mean)
            .filter(|d| keep(*d))
            .collect();
        (d.iter().map(|d| d * d).sum::<f64>() / d.len().max(1) as f64).sqrt()
    };
    let untrimmed = rms_about(&|_| true);
    // Trimmed as the peak fit is, so that neither model gains by dropping outliers.
    let flat_rms = rms_about(&|d| d.abs() <= 3.0 * untrimmed.max(0.01));
    let mut radii: Vec<f64> = tops.iter().map(|t| t.radius_m).collect();
    radii.sort_by(f64::total_cmp);
    let r = radii[radii.len() / 2].max(0.05);
    let row = |t: &TopView| nalgebra::Vector3::new(1.0, t.slope * t.along.x, t.slope * t.along.y);
    // Observations of 5 cm (the information unit), the prior on `o` in the same units.
    let solve = |keep: &dyn Fn(&TopView) -> bool| {
        let mut a = nalgebra::Matrix3::from_diagonal(&Vector3::new(
            0.0,
            0.05f64.powi(2) / (r * r),
            0.05f64.powi(2) / (r * r),
        ));
        let mut b = Vector3::zeros();
        let mut used = 0usize;
        for t in tops.iter().filter(|t| keep(t)) {
            let x = row(t);
            a += x * x.transpose();
            b += x * t.at_axis_m;
            used += 1;
        }
        let inv = a.try_inverse()?;
        let sol = inv * b;
        let rms = (tops
            .iter()
            .filter(|t| keep(t))
            .map(|t| (t.at_axis_m - row(t).dot(&sol)).powi(2))
            .sum::<f64>()
            / used.max(1) as f64)
            .sqrt();
        Some((sol, rms, inv[(0, 0)], used))
    };
    let Some((sol, rms, _, _)) = solve(&|_| true) else {
        return flat;
    };
    let Some((sol, peak_rms, var_h, used)) =
        solve(&|t| (t.at_axis_m - row(t).dot(&sol)).abs() <= 3.0 * rms.max(0.01))
    else {
        return flat;
    };
    if used < MIN_TOPS_FOR_PEAK
        || !sol.iter().all(|v| v.is_finite())
        || peak_rms >= PEAK_RESIDUAL_RATIO * flat_rms
        || sol.x <= flat.0
    {
        return flat;
    }
    // Standard error of the fitted height (views of one camera are correlated: a lower bound).
    (sol.x, peak_rms * var_h.max(0.0).sqrt())
}

/// Errors of the inventory exports.
#[derive(Debug, thiserror::Error)]
pub enum InventoryError {
    /// Writing the export failed.
    #[error("writing the inventory export: {source}")]
    Write {
        #[source]
        source: std::io::Error,
    },
}

/// The inventory.
#[derive(Debug, Clone)]
pub struct Inventory {
    entries: Vec<Entry>,
    next_id: u64,
    pub z_bounds_m: [f64; 2],
    pub z_score: f64,
    /// WGS84 origin of the site frame: lat, lon (degrees), altitude (m).
    pub origin: [f64; 3],
    /// An item without a fix for this long is marked removed, µs.
    pub removed_after_us: u64,
    /// (merged id, surviving id) since the last [`Inventory::take_merged`].
    merged: Vec<(u64, u64)>,
    /// Fixes per class so far (the removal rule's evidence).
    class_fixes: std::collections::HashMap<String, u64>,
    /// Fixes dropped because their views see different known items (a cross-view pairing
    /// of neighbours: a ghost).
    pub ghost_fixes: u64,
    /// Fixes that only confirmed a known item along their bearing (a single view of it
    /// whose depth is off, e.g. its base hidden by something in front).
    pub bearing_only_fixes: u64,
    /// Fixes without a seen foot that no known item explained (dropped: no range).
    pub rangeless_fixes: u64,
    /// Fixes too uncertain to tell two known items apart (dropped).
    pub ambiguous_fixes: u64,
    /// Fixes since the last [`Inventory::refresh_hidden`].
    since_refresh: u32,
    /// Window of the support rate in fixes of a class ([`SUPPORT_WINDOW_FIXES`]).
    pub support_window_fixes: f64,
    /// Fit each item's cuboid footprint to its views' box edges ([`fit_footprint`]). Off by
    /// default: the model is the simulator's own equipment shape (every hil-sim item is a
    /// cuboid), real breakers, disconnectors and posts are not, and on the scenarios it
    /// moved nothing beyond the run-to-run spread (review of inv30).
    pub footprint_fit: bool,
    /// Place wide items at the centre of their views' visual hull ([`hull::hull_centre`])
    /// rather than where their box-centre rays meet. Off by default (review of inv31): its
    /// traces assume a prism with a known flat top (bushings above a tank bias it ~5 cm per
    /// metre), a box cut at its top or bottom still counts as clear, nothing checks the hull
    /// against the item's width, and its one blind figure got worse (3.9 → 4.8 cm).
    pub wide_centre: bool,
}

/// Window of the support rate, in fixes of the item's class: placements older than this
/// (exponentially) stop counting. Without it an item absent for weeks came back below its
/// class's share (its old count over all the class's fixes since its first) and stayed
/// hidden for days; a run of minutes (a few thousand fixes per class) is well inside it.
const SUPPORT_WINDOW_FIXES: f64 = 50_000.0;

/// Evaluations of the export's filters in a row that must disagree with an item's `hidden`
/// flag before it flips (≈ 0.5 s of a yard's fixes; longer where fixes are rarer).
const HIDDEN_HYSTERESIS: u8 = 2;

/// Fixes between two evaluations of the export's filters for the anchors
/// ([`Inventory::refresh_hidden`]): the yard makes about 100 fixes a second.
const HIDDEN_REFRESH_FIXES: u32 = 25;

/// A weighted robust mean (see [`robust_weighted`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobustMean {
    pub mean: Vector3<f64>,
    /// Points kept.
    pub kept: usize,
    /// Summed weight of the kept points.
    pub weight: f64,
    /// Weighted horizontal standard deviation of the kept points, metres.
    pub spread_m: f64,
    /// Horizontal standard error of the mean, metres.
    pub sigma_m: f64,
}

/// S2 Algorithm 3.1 on weighted points: altitude bounds, then the z-score filter on distances
/// to the weighted mean (Eq. 3.3), repeated until nothing is dropped.
pub fn robust_weighted(
    points: &[Vector3<f64>],
    weights: &[f64],
    z_bounds_m: [f64; 2],
    z_max: f64,
) -> Option<RobustMean> {
    let mut kept: Vec<(Vector3<f64>, f64)> = points
        .iter()
        .zip(weights)
        .filter(|(p, w)| p.z >= z_bounds_m[0] && p.z <= z_bounds_m[1] && **w > 0.0)
        .map(|(p, w)| (*p, *w))
        .collect();
    let mean_of = |k: &[(Vector3<f64>, f64)]| {
        let w: f64 = k.iter().map(|(_, w)| w).sum();
        (k.iter().map(|(p, w)| p * *w).sum::<Vector3<f64>>() / w, w)
    };
    loop {
        if kept.is_empty() {
            return None;
        }
        let (mean, _) = mean_of(&kept);
        let dists: Vec<f64> = kept.iter().map(|(p, _)| (p - mean).norm()).collect();
        let mu = dists.iter().sum::<f64>() / dists.len() as f64;
        let sd = (dists.iter().map(|d| (d - mu).powi(2)).sum::<f64>() / dists.len() as f64).sqrt();
        let before = kept.len();
        if sd > 1e-9 && kept.len() > 3 {
            let mut i = 0;
            kept.retain(|_| {
                let z = (dists[i] - mu) / sd;
                i += 1;
                z <= z_max
            });
        }
        if kept.len() == before || kept.is_empty() {
            if kept.is_empty() {
                return None;
            }
            let (mean, w) = mean_of(&kept);
            let w2: f64 = kept.iter().map(|(_, w)| w * w).sum();
            let var = kept
                .iter()
                .map(|(p, wi)| wi * (p.xy() - mean.xy()).norm_squared())
                .sum::<f64>()
                / w;
            // Effective number of points of the weighted mean, (Σw)² / Σw².
            let n_eff = (w * w / w2).max(1.0);
            let sigma = (var / n_eff).max(1.0 / w).sqrt();
            return Some(RobustMean {
                mean,
                kept: kept.len(),
                weight: w,
                spread_m: var.sqrt(),
                sigma_m: sigma,
            });
        }
    }
}

/// WGS84 geodetic (lat°, lon°, alt m) of an ENU point relative to a geodetic origin
/// (lat°, lon°, alt m), through the one geodesy of `geometry::geo`.
pub fn wgs84_from_enu(origin: [f64; 3], enu_m: [f64; 3]) -> [f64; 3] {
    let frame = geometry::geo::EnuFrame::new(geometry::geo::Wgs84 {
        lat_deg: origin[0],
        lon_deg: origin[1],
        alt_m: origin[2],
    });
    let p = frame.wgs84_from_enu(&Vector3::from(enu_m));
    [p.lat_deg, p.lon_deg, p.alt_m]
}

impl Inventory {
    /// An empty inventory for a site with the given WGS84 origin.
    pub fn new(origin: [f64; 3], z_bounds_m: [f64; 2], z_score: f64) -> Self {
        Self {
            entries: Vec::new(),
            next_id: 1,
            z_bounds_m,
            z_score,
            origin,
            removed_after_us: 86_400_000_000,
            merged: Vec::new(),
            class_fixes: std::collections::HashMap::new(),
            ghost_fixes: 0,
            bearing_only_fixes: 0,
            rangeless_fixes: 0,
            ambiguous_fixes: 0,
            since_refresh: 0,
            support_window_fixes: SUPPORT_WINDOW_FIXES,
            footprint_fit: false,
            wide_centre: false,
        }
    }

    /// Brings back stored items (a host restart): their ids, positions and heights, so
    /// fixes of the same objects continue them. Rows from before stable ids (no position σ)
    /// come back unconfirmed: their id is kept for the object at that place, but they are not
    /// reported, and explain nothing, until fresh fixes confirm them. New ids start above
    /// `highest_id` (every id ever stored, merged ones included, so none is reused).
    ///
    /// A row stored with fewer kept fixes than [`SUPPORT_SHARE`] of its class's median comes
    /// back unconfirmed too: an item reported in a run's first seconds and then found a
    /// ghost (its row is no longer written, so its count stays where it was while its
    /// neighbours' grow) must not return as a confirmed item.
    pub fn restore(&mut self, items: &[InventoryItem], highest_id: u64) {
        self.next_id = self.next_id.max(highest_id + 1);
        let mut kept_by_class: std::collections::HashMap<&str, Vec<f64>> =
            std::collections::HashMap::new();
        for i in items.iter().filter(|i| i.position_sigma_m > 0.0) {
            kept_by_class
                .entry(i.class.as_str())
                .or_default()
                .push(f64::from(i.fixes_kept));
        }
        let class_median: std::collections::HashMap<&str, f64> = kept_by_class
            .iter()
            .filter_map(|(c, v)| median(v).map(|m| (*c, m)))
            .collect();
        for i in items {
            if self.entries.iter().any(|e| e.id == i.id) {
                continue;
            }
            let position = Vector3::from(i.position_m);
            let weak = f64::from(i.fixes_kept)
                < SUPPORT_SHARE * class_median.get(i.class.as_str()).copied().unwrap_or(0.0);
            // A row without the evidence counters (written before they were stored) has
            // nothing the ghost rules could judge it by: unconfirmed too.
            let legacy = i.position_sigma_m <= 0.0 || weak || i.evidence.is_none();
            let sigma = if legacy {
                DEFAULT_SIGMA_M
            } else {
                i.position_sigma_m
            }
            .max(0.01);
            let mut e = Entry::new(i.id, &i.class, position, sigma, i.first_seen_us);
            e.last_seen_us = i.last_seen_us;
            e.removed_us = i.removed_us;
            e.restored = true;
            if let (false, Some(ev)) = (legacy, i.evidence) {
                e.placed = ev.placed;
                // The windowed count as of its last sighting, its placements taken as spread
                // evenly since its first (the store keeps the count, not their times).
                let span = ev
                    .class_fixes_at_seen
                    .saturating_sub(ev.class_fixes_at_first.unwrap_or(0))
                    .max(1) as f64;
                let w = self.support_window_fixes;
                e.placed_ew =
                    f64::from(ev.placed) * (w / span * (1.0 - (-span / w).exp())).min(1.0);
                e.placed_stamp = ev.class_fixes_at_seen;
                e.multi_placed = ev.multi_placed;
                e.footed = ev.footed;
                e.feet_agree = ev.feet_agree;
                e.feet_disagree = ev.feet_disagree;
                e.class_fixes_at_first = ev.class_fixes_at_first;
                e.class_fixes_at_seen = ev.class_fixes_at_seen;
                // The class's counter continues from the highest stamp stored: a row not
                // written for long (hidden, or gone) is then judged against the fixes its
                // class had since, not against the counter of its own last write.
                let n = self.class_fixes.entry(i.class.clone()).or_insert(0);
                *n = (*n).max(ev.class_fixes_at_seen);
                e.fixes_total = i.fixes_total;
                e.kept = i.fixes_kept;
                e.spread_m = i.spread_m;
                e.prior = Some(Prior {
                    position,
                    weight: 1.0 / (sigma * sigma),
                    height_m: i.height_m,
                    height_sigma_m: i.height_sigma_m,
                    radius_m: i.radius_m,
                    fixes_kept: i.fixes_kept,
                    ground_offset_m: ev
                        .ground_offset_m
                        .map(|d| d.clamp(-GROUND_SINK_SIGMA_M, MAX_PLINTH_M)),
                });
                e.ground_offset_m = ev
                    .ground_offset_m
                    .unwrap_or(0.0)
                    .clamp(-GROUND_SINK_SIGMA_M, MAX_PLINTH_M);
            }
            e.refresh_radius();
            self.entries.push(e);
            self.next_id = self.next_id.max(i.id + 1);
        }
    }

    /// The gate of entry `k` for a fix of horizontal σ `sigma_m`: the larger of 3σ and the
    /// object's footprint radius, at most half the way to its nearest neighbour of the class.
    fn gate_m(&self, k: usize, sigma_m: f64) -> f64 {
        let e = &self.entries[k];
        let nearest = self
            .entries
            .iter()
            .enumerate()
            // A one-fix entry (a stray pairing, or an object just seen) does not narrow gates,
            // nor does one made mostly of fixes whose feet disagree (a ghost).
            .filter(|(j, o)| {
                *j != k
                    && o.class == e.class
                    && o.fixes_total >= 2
                    && !o.hidden
                    && !o.mostly_disagreeing()
            })
            .map(|(_, o)| (o.robust.xy() - e.robust.xy()).norm())
            .fold(2.0 * MAX_GATE_M, f64::min);
        let g = (3.0 * (sigma_m * sigma_m + e.sigma_m * e.sigma_m).sqrt())
            .max(e.radius_m())
            .clamp(MIN_GATE_M, MAX_GATE_M);
        g.min(nearest / 2.0)
    }

    /// The anchored item of `class` a bearing passes through — horizontally within the item's
    /// radius, in front of the camera, and at a range where the ray is between the ground and
    /// the item's top (a ray that has hit the ground explains nothing beyond) — the one
    /// nearest in depth to `near`. With `in_front_margin_m`, only an item no farther than
    /// `near` plus its radius and that margin counts: a hidden base pushes a single view's
    /// ground fix away from the camera, and its near edge is at most a radius in front.
    fn explaining(
        &self,
        class: &str,
        exclude: Option<usize>,
        bearing: &(Vector3<f64>, Vector3<f64>),
        near: &Vector3<f64>,
        in_front_margin_m: Option<f64>,
    ) -> Option<usize> {
        let (o, d) = bearing;
        let hn = d.xy().norm();
        if hn < 1e-9 {
            return None;
        }
        let h = d.xy() / hn;
        let fix_depth = (near - o).xy().dot(&h);
        (0..self.entries.len())
            .filter(|&k| {
                Some(k) != exclude && self.entries[k].class == class && self.entries[k].anchored()
            })
            .filter_map(|k| {
                let e = &self.entries[k];
                let v = (e.robust - o).xy();
                let along = v.dot(&h);
                let lateral = (v - h * along).norm();
                let r = e.radius_m().max(MIN_GATE_M);
                let behind = in_front_margin_m.is_some_and(|m| along > fix_depth + r + m);
                if along <= 0.0 || lateral > r || behind {
                    return None;
                }
                // Height of the ray above the item's ground where it passes the item.
                let z = o.z + d.z * (along / hn) - e.robust.z;
                (z >= -0.2 && z <= e.top_m() + 0.3).then_some(((along - fix_depth).abs(), k))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, k)| k)
    }

    /// Adds one fix of an equipment object; returns the object id, or `None` when the fix
    /// was dropped as a ghost (its views see different known items).
    pub fn add_fix(&mut self, fix: &EquipmentFix) -> Option<u64> {
        self.since_refresh += 1;
        if self.since_refresh >= HIDDEN_REFRESH_FIXES {
            self.since_refresh = 0;
            self.refresh_hidden();
        }
        let sigma = if fix.sigma_m.is_finite() && fix.sigma_m > 0.0 {
            fix.sigma_m
        } else {
            DEFAULT_SIGMA_M
        }
        .max(0.005);
        // A fix whose own 3σ holds two anchored items of its class, neither clearly the
        // nearer (a single view's range, a pair of facing cameras), cannot say which of them
        // it saw: it would only pull one towards the other, or start a ghost between them.
        // It still tells that the nearer is there (its last sighting).
        // Distances in the fix's own 2 × 2 covariance (with the item's σ): a two-view fix
        // 6 cm across and 0.7 m along does not hold a neighbour across the row.
        let cov = fix
            .cov_xy
            .filter(|c| c.iter().all(|v| v.is_finite()) && c[(0, 0)] > 0.0 && c.determinant() > 0.0)
            .unwrap_or_else(|| Matrix2::identity() * (sigma * sigma));
        let mahalanobis = |e: &Entry| {
            let d = (e.robust - fix.point_m).xy();
            let c = cov + Matrix2::identity() * (e.sigma_m * e.sigma_m + 1e-6);
            c.try_inverse()
                .map_or(f64::INFINITY, |i| d.dot(&(i * d)).max(0.0).sqrt())
        };
        let mut near: Vec<(f64, usize)> = (0..self.entries.len())
            .filter(|&k| {
                let e = &self.entries[k];
                e.class == fix.class
                    && e.anchored()
                    && (e.robust.xy() - fix.point_m.xy()).norm()
                        <= AMBIGUOUS_MAHALANOBIS * (sigma + e.sigma_m)
            })
            .map(|k| (mahalanobis(&self.entries[k]), k))
            .filter(|(d, _)| *d <= AMBIGUOUS_MAHALANOBIS)
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        if let [(d1, k1), (d2, _), ..] = near.as_slice() {
            if *d2 < 2.0 * d1 {
                let e = &mut self.entries[*k1];
                e.last_seen_us = e.last_seen_us.max(fix.time_us);
                self.ambiguous_fixes += 1;
                return None;
            }
        }
        // Only items within the largest gate can hold the fix: O(items) per fix.
        let best = (0..self.entries.len())
            .filter(|&k| {
                let e = &self.entries[k];
                e.class == fix.class && (e.robust.xy() - fix.point_m.xy()).norm() <= MAX_GATE_M
            })
            .filter_map(|k| {
                let d = (self.entries[k].robust.xy() - fix.point_m.xy()).norm();
                let g = self.gate_m(k, sigma);
                (d <= g).then_some((d / g, k))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, k)| k);
        if self.feet_elsewhere(fix, best) {
            // Most of its seen feet stand at other known items its rays pass through: views
            // of neighbours whose rays cross here. It moves nothing and counts against
            // the item it landed on (a ghost is made of these).
            self.ghost_fixes += 1;
            let k = best?;
            let e = &mut self.entries[k];
            e.feet_disagree = e.feet_disagree.saturating_add(1);
            e.fixes_total = e.fixes_total.saturating_add(1);
            return Some(e.id);
        }
        let best_anchored = best.is_some_and(|k| self.entries[k].anchored());
        if (!best_anchored || !fix.ground_seen) && !fix.bearings.is_empty() {
            // Not where a known item is, or placed without a seen foot: is it a known item
            // seen wrongly?
            let margin = (fix.bearings.len() == 1 || !fix.ground_seen)
                .then_some((2.0 * sigma).min(EXPLAIN_BEHIND_M));
            let offset = self.fix_offset_m(fix, best);
            let explained: Vec<Option<usize>> = fix
                .bearings
                .iter()
                .enumerate()
                .map(|(i, b)| {
                    let x = self.explaining(&fix.class, None, b, &fix.point_m, margin)?;
                    // A seen foot at the fix says the view sees an object here, whatever
                    // else its ray passes through (a bay's centre breaker has a neighbour
                    // behind or in front of it along every corner's view).
                    match fix.feet.iter().find(|f| f.bearing == i) {
                        Some(f) if !self.foot_at(x, f, &fix.point_m, offset) => None,
                        _ => Some(x),
                    }
                })
                .collect();
            let all_explained = explained.iter().all(Option::is_some);
            let mut by: Vec<usize> = explained.iter().flatten().copied().collect();
            by.sort_unstable();
            by.dedup();
            if all_explained && by.len() >= 2 {
                // Its views look at different known items: a cross-view pairing of neighbours.
                self.ghost_fixes += 1;
                return None;
            }
            if all_explained && by.len() == 1 {
                // Every view looks straight at one known item, but the fix is not where it is:
                // the depth is wrong (a hidden base, a box cut by an occluder), not a new object.
                let class_fixes = self.count_class_fix(&fix.class);
                let e = &mut self.entries[by[0]];
                e.fixes_total += 1;
                e.last_seen_us = e.last_seen_us.max(fix.time_us);
                e.class_fixes_at_seen = class_fixes;
                self.bearing_only_fixes += 1;
                return Some(e.id);
            }
        }
        if !fix.ground_seen {
            // No range and no known item along its views: it places nothing.
            self.rangeless_fixes += 1;
            return None;
        }
        let k = match best {
            Some(k) => k,
            None => {
                let id = self.next_id;
                self.next_id += 1;
                self.entries
                    .push(Entry::new(id, &fix.class, fix.point_m, sigma, fix.time_us));
                self.entries.len() - 1
            }
        };
        if fix.foot_z.is_some_and(|z| z.is_nan() || z > MAX_FOOT_Z) {
            // Its views' feet say it is not where it was placed: it counts against the item
            // it landed on (a ghost is made of these) but moves nothing, and is no sighting
            // (a removed item where neighbours' rays cross must still be marked removed).
            // Nor is it the class's removal evidence: a fix that refreshes no item must not
            // count towards removing the item it was a view of.
            let entry = &mut self.entries[k];
            entry.feet_disagree = entry.feet_disagree.saturating_add(1);
            entry.fixes_total = entry.fixes_total.saturating_add(1);
            return Some(entry.id);
        }
        let class_fixes = self.count_class_fix(&fix.class);
        let (z_bounds, z_score) = (self.z_bounds_m, self.z_score);
        let window = self.support_window_fixes;
        let entry = &mut self.entries[k];
        if fix.foot_z.is_some() {
            entry.feet_agree = entry.feet_agree.saturating_add(1);
        }
        if !fix.footless {
            entry.footed = entry.footed.saturating_add(1);
        }
        entry.placed = entry.placed.saturating_add(1);
        entry.count_placed(class_fixes, window);
        if fix.bearings.len() != 1 {
            entry.multi_placed = entry.multi_placed.saturating_add(1);
        }
        if entry.fixes.len() >= MAX_FIXES {
            entry.fixes.remove(0);
            entry.weights.remove(0);
        }
        entry.fixes.push(fix.point_m);
        entry.weights.push(1.0 / (sigma * sigma));
        if let Some(h) = fix.height_m.filter(|h| h.is_finite()) {
            if entry.heights.len() >= MAX_FIXES {
                entry.heights.remove(0);
            }
            entry.heights.push(h);
        }
        let excess = (entry.tops.len() + fix.tops.len()).saturating_sub(MAX_TOPS);
        entry.tops.drain(..excess.min(entry.tops.len()));
        entry.tops.extend(fix.tops.iter().copied());
        for f in &fix.feet {
            if let Some(b) = fix.bearings.get(f.bearing) {
                if entry.feet_log.len() >= KEPT_FEET {
                    entry.feet_log.remove(0);
                }
                entry.feet_log.push((*b, *f));
            }
        }
        if let Some(r) = fix.radius_m.filter(|r| r.is_finite() && *r > 0.0) {
            if entry.radii.len() >= MAX_FIXES {
                entry.radii.remove(0);
            }
            entry.radii.push(r);
            entry.refresh_radius();
        }
        if entry.sets.last() != Some(&fix.time_us) {
            if entry.sets.len() >= KEPT_SETS {
                entry.sets.remove(0);
            }
            entry.sets.push(fix.time_us);
        }
        entry.class_fixes_at_seen = class_fixes;
        entry.class_fixes_at_first.get_or_insert(class_fixes);
        if let [(origin, dir)] = fix.bearings.as_slice() {
            if entry.bearings.len() >= KEPT_BEARINGS {
                entry.bearings.remove(0);
            }
            entry.bearings.push(Bearing {
                origin: *origin,
                dir: *dir,
                margin_m: (2.0 * sigma).min(EXPLAIN_BEHIND_M),
            });
        }
        entry.fixes_total += 1;
        entry.last_seen_us = entry.last_seen_us.max(fix.time_us);
        entry.removed_us = None;
        entry.update(z_bounds, z_score);
        if self.footprint_fit || self.wide_centre {
            entry.boxes_since_fit += add_boxes(&mut entry.cameras, &fix.boxes);
        }
        if entry.boxes_since_fit >= FIT_EVERY_BOXES {
            entry.boxes_since_fit = 0;
            if self.wide_centre {
                entry.refresh_hull_centre();
            }
            if self.footprint_fit {
                let size = self.class_size_m(k);
                self.entries[k].refit_footprint(size);
            }
        }
        Some(self.merge_overlapping(k))
    }

    /// Whether most (and at least two) of a fix's seen feet stand at another anchored item
    /// of its class that their view's ray passes through rather than at the fix: each such
    /// foot is nearer that item than the fix by more than its own 1σ along the view. A true
    /// object's feet are at itself, whatever stands behind or in front of it along the view;
    /// where the rays of neighbours cross (four corner views of a bay can all meet 0.9 m
    /// behind the breakers they look at) each foot is at its own breaker. `landed` (the item
    /// the fix would join) is not such another item.
    fn feet_elsewhere(&self, fix: &EquipmentFix, landed: Option<usize>) -> bool {
        if fix.feet.len() < 2 {
            return false;
        }
        let offset = self.fix_offset_m(fix, landed);
        let elsewhere = fix
            .feet
            .iter()
            .filter(|f| {
                fix.bearings.get(f.bearing).is_some_and(|b| {
                    self.foot_elsewhere(&fix.class, landed, b, f, &fix.point_m, offset)
                })
            })
            .count();
        elsewhere >= 2 && 2 * elsewhere > fix.feet.len()
    }

    /// Whether foot `f` of the view along `bearing` stands at another anchored item of
    /// `class` (not `landed`) that the ray passes through, rather than at `point_m`.
    fn foot_elsewhere(
        &self,
        class: &str,
        landed: Option<usize>,
        bearing: &(Vector3<f64>, Vector3<f64>),
        f: &FootView,
        point_m: &Vector3<f64>,
        offset_m: f64,
    ) -> bool {
        self.explaining(class, landed, bearing, &f.ground_m, None)
            .is_some_and(|x| self.foot_at(x, f, point_m, offset_m))
    }

    /// Whether foot `f` stands at item `x` rather than at `point_m`: nearer it along its
    /// view by more than [`ELSEWHERE_MARGIN_SIGMA`] of its σ, each side with its own ground
    /// offset taken out (`x`'s, and `offset_m` for `point_m`): an item on a plinth has all
    /// its feet beyond it, and they are its feet, not the neighbour's behind it.
    fn foot_at(&self, x: usize, f: &FootView, point_m: &Vector3<f64>, offset_m: f64) -> bool {
        let a = f.range_per_height.max(0.0);
        let off =
            |p: &Vector3<f64>, d: f64| (f.along.xy().dot(&(f.ground_m - p).xy()) - a * d).abs();
        let e = &self.entries[x];
        off(&e.robust, e.ground_offset_m) + ELSEWHERE_MARGIN_SIGMA * f.sigma_m
            < off(point_m, offset_m)
    }

    /// The ground offset a fix's feet are judged with: that of the item it lands on, else
    /// its own from its feet when it has [`MIN_FEET_FOR_OFFSET`] of them, else 0.
    fn fix_offset_m(&self, fix: &EquipmentFix, landed: Option<usize>) -> f64 {
        match landed {
            // A restored item's stored offset counts before its feet log refills.
            Some(k)
                if !self.entries[k].feet_log.is_empty()
                    || self.entries[k]
                        .prior
                        .as_ref()
                        .is_some_and(|p| p.ground_offset_m.is_some()) =>
            {
                self.entries[k].ground_offset_m
            }
            _ if fix.feet.len() >= MIN_FEET_FOR_OFFSET => ground_offset_m(&fix.point_m, &fix.feet),
            _ => 0.0,
        }
    }

    /// An item most of whose logged feet (at least three) stand at other anchored items: it
    /// was made where neighbours' rays cross before those neighbours were known (the first
    /// seconds of a run), and is not reported.
    fn feet_stand_elsewhere(&self, k: usize) -> bool {
        let e = &self.entries[k];
        if e.feet_log.len() < 3 {
            return false;
        }
        let elsewhere = e
            .feet_log
            .iter()
            .filter(|(b, f)| {
                self.foot_elsewhere(&e.class, Some(k), b, f, &e.robust, e.ground_offset_m)
            })
            .count();
        elsewhere >= 3 && 2 * elsewhere > e.feet_log.len()
    }

    /// The sides (long, short) the other fitted items of entry `k`'s class agree on: their
    /// medians, when [`MIN_CLASS_FITS`] of them have a fit.
    fn class_size_m(&self, k: usize) -> Option<[f64; 2]> {
        let class = &self.entries[k].class;
        let (mut long, mut short) = (Vec::new(), Vec::new());
        for (j, e) in self.entries.iter().enumerate() {
            if let (true, Some(f)) = (j != k && &e.class == class, &e.footprint) {
                long.push(f.size_m[0].max(f.size_m[1]));
                short.push(f.size_m[0].min(f.size_m[1]));
            }
        }
        if long.len() < MIN_CLASS_FITS {
            return None;
        }
        Some([median(&long)?, median(&short)?])
    }

    /// Counts one fix of `class`; returns the class's count.
    fn count_class_fix(&mut self, class: &str) -> u64 {
        let n = self.class_fixes.entry(class.to_string()).or_insert(0);
        *n += 1;
        *n
    }

    /// Merges entry `k` with the nearest other of its class closer than their footprints
    /// allow (80 % of the sum of their radii): two real objects cannot overlap, so these are
    /// one object seen twice — unless both were fixed in one frame set (then they are two).
    /// The item users know survives: reported before unreported, then the one with more
    /// fixes, then the older id. Returns the id of the item that holds entry `k`'s fixes.
    fn merge_overlapping(&mut self, k: usize) -> u64 {
        let (class, pos, r) = {
            let e = &self.entries[k];
            (e.class.clone(), e.robust, e.radius_m())
        };
        let candidate = (0..self.entries.len())
            .filter(|&j| {
                let o = &self.entries[j];
                j != k
                    && o.class == class
                    && (o.robust.xy() - pos.xy()).norm() < 0.8 * (r + o.radius_m())
                    && !o.sets.iter().any(|t| self.entries[k].sets.contains(t))
            })
            .min_by(|&a, &b| {
                let d = |j: usize| (self.entries[j].robust.xy() - pos.xy()).norm();
                d(a).total_cmp(&d(b))
            });
        let Some(j) = candidate else {
            return self.entries[k].id;
        };
        let rank = |e: &Entry| (e.reported(), e.fixes_total, std::cmp::Reverse(e.id));
        let (keep, gone) = if rank(&self.entries[j]) > rank(&self.entries[k]) {
            (j, k)
        } else {
            (k, j)
        };
        let g = self.entries[gone].clone();
        let e = &mut self.entries[keep];
        e.fixes.extend(g.fixes);
        e.weights.extend(g.weights);
        e.heights.extend(g.heights);
        e.tops.extend(g.tops);
        // The survivor keeps its own feet log (and so its own ground offset): the other is
        // most often a ghost where neighbours' rays cross, whose feet stand at those
        // neighbours and whose δ says nothing about this object.
        let excess = e.tops.len().saturating_sub(MAX_TOPS);
        e.tops.drain(..excess);
        e.radii.extend(g.radii);
        e.bearings.extend(g.bearings);
        e.sets.extend(g.sets);
        e.sets.sort_unstable();
        e.sets.dedup();
        let excess = e.fixes.len().saturating_sub(MAX_FIXES);
        e.fixes.drain(..excess);
        e.weights.drain(..excess);
        let excess = e.heights.len().saturating_sub(MAX_FIXES);
        e.heights.drain(..excess);
        let excess = e.radii.len().saturating_sub(MAX_FIXES);
        e.radii.drain(..excess);
        let excess = e.bearings.len().saturating_sub(KEPT_BEARINGS);
        e.bearings.drain(..excess);
        let excess = e.sets.len().saturating_sub(KEPT_SETS);
        e.sets.drain(..excess);
        e.fixes_total += g.fixes_total;
        // The survivor keeps its own disagreements: a ghost next to a real item must not
        // carry its ghost-making into it.
        e.feet_agree = e.feet_agree.saturating_add(g.feet_agree);
        e.footed = e.footed.saturating_add(g.footed);
        e.placed = e.placed.saturating_add(g.placed);
        let now = e.placed_stamp.max(g.placed_stamp);
        let decayed = |ew: f64, stamp: u64| {
            ew * (-(now.saturating_sub(stamp) as f64) / self.support_window_fixes).exp()
        };
        e.placed_ew = decayed(e.placed_ew, e.placed_stamp) + decayed(g.placed_ew, g.placed_stamp);
        e.placed_stamp = now;
        e.class_fixes_at_first = match (e.class_fixes_at_first, g.class_fixes_at_first) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        e.multi_placed = e.multi_placed.saturating_add(g.multi_placed);
        e.first_seen_us = e.first_seen_us.min(g.first_seen_us);
        e.last_seen_us = e.last_seen_us.max(g.last_seen_us);
        e.class_fixes_at_seen = e.class_fixes_at_seen.max(g.class_fixes_at_seen);
        if e.prior.is_none() {
            // Its stored position and height, not its ground offset (see the feet log).
            e.prior = g.prior.map(|p| Prior {
                ground_offset_m: None,
                ..p
            });
        }
        e.refresh_radius();
        e.update(self.z_bounds_m, self.z_score);
        let survivor = e.id;
        self.merged.push((g.id, survivor));
        self.entries.remove(gone);
        survivor
    }

    /// An item only (or, anchored, mostly: [`SHADOW_SINGLE_SHARE`]) single views placed,
    /// most of whose bearings pass through one other, anchored item: those views saw that
    /// item with a wrong depth (its base hidden), so it is not reported.
    fn is_shadow(&self, k: usize) -> bool {
        let e = &self.entries[k];
        let mostly_single = f64::from(e.placed - e.multi_placed.min(e.placed))
            > SHADOW_SINGLE_SHARE * f64::from(e.placed);
        if (e.anchored() && !mostly_single) || e.bearings.is_empty() {
            return false;
        }
        let mut by: Vec<usize> = e
            .bearings
            .iter()
            .filter_map(|b| {
                self.explaining(
                    &e.class,
                    Some(k),
                    &(b.origin, b.dir),
                    &e.robust,
                    Some(b.margin_m),
                )
            })
            .collect();
        by.sort_unstable();
        let most = by
            .chunk_by(|a, b| a == b)
            .map(<[usize]>::len)
            .max()
            .unwrap_or(0);
        2 * most > e.bearings.len()
    }

    /// Marks as removed each item without a fix for `removed_after_us` while the cameras
    /// kept fixing the rest of its class ([`REMOVAL_EVIDENCE_PER_ITEM`] fixes per item of the
    /// class since it was last fixed: a dark night or a dead camera is not evidence), and
    /// forgets never-reported strays after [`UNREPORTED_TTL_US`].
    pub fn mark_removed(&mut self, now_us: u64) {
        self.refresh_hidden();
        self.entries.retain(|e| {
            e.reported() || e.restored || now_us.saturating_sub(e.last_seen_us) <= UNREPORTED_TTL_US
        });
        let mut per_class: std::collections::HashMap<&str, u64> = std::collections::HashMap::new();
        for e in self.entries.iter().filter(|e| e.reported()) {
            *per_class.entry(e.class.as_str()).or_insert(0) += 1;
        }
        let due: Vec<usize> = (0..self.entries.len())
            .filter(|&k| {
                let e = &self.entries[k];
                let class_now = self.class_fixes.get(&e.class).copied().unwrap_or(0);
                let items = per_class.get(e.class.as_str()).copied().unwrap_or(1);
                // A hidden item is judged like any other (a real object the support rule
                // holds back for a while must still be marked removed when it goes); its
                // flag is frozen while removed, so it is not shown again, as removed.
                e.reported()
                    && e.removed_us.is_none()
                    && now_us.saturating_sub(e.last_seen_us) > self.removed_after_us
                    && class_now.saturating_sub(e.class_fixes_at_seen)
                        >= REMOVAL_EVIDENCE_PER_ITEM * items
            })
            .collect();
        for k in due {
            self.entries[k].removed_us = Some(now_us);
        }
    }

    /// (merged id, surviving id) pairs since the last call (their stored rows are stale).
    pub fn take_merged(&mut self) -> Vec<(u64, u64)> {
        std::mem::take(&mut self.merged)
    }

    /// Gives back pairs [`Inventory::take_merged`] took whose rows could not be updated.
    pub fn keep_merged(&mut self, mut ids: Vec<(u64, u64)>) {
        ids.append(&mut self.merged);
        self.merged = ids;
    }

    /// Which entries the export shows: reported, placed often enough for their class
    /// ([`SUPPORT_SHARE`]), not a shadow and without most feet at other items. O(48 n²).
    fn shown(&self) -> Vec<bool> {
        // Median share of each class's anchored items in their class's fixes since each
        // first appeared: a rate, so an item installed on day 90 is judged by its fixes
        // since day 90, not against counts its neighbours built up over 90 days.
        // Over a window (SUPPORT_WINDOW_FIXES): an item back after weeks away is judged by
        // its recent placements, not by a count its absence diluted.
        let share = |e: &Entry| {
            e.placed_rate(
                self.class_fixes.get(&e.class).copied().unwrap_or(0),
                self.support_window_fixes,
            )
        };
        let mut by_class: std::collections::HashMap<&str, Vec<f64>> =
            std::collections::HashMap::new();
        for e in self.entries.iter().filter(|e| e.anchored()) {
            by_class.entry(e.class.as_str()).or_default().push(share(e));
        }
        let support: std::collections::HashMap<&str, f64> = by_class
            .iter()
            .filter_map(|(c, v)| median(v).map(|m| (*c, m)))
            .collect();
        self.entries
            .iter()
            .enumerate()
            .map(|(k, e)| {
                // A removed item is shown as removed: its share falls once it is gone, and
                // it was judged when it was marked ([`Inventory::mark_removed`]).
                e.reported()
                    && (e.removed_us.is_some()
                        || share(e)
                            >= SUPPORT_SHARE
                                * support.get(e.class.as_str()).copied().unwrap_or(0.0))
                    && !self.is_shadow(k)
                    && !self.feet_stand_elsewhere(k)
            })
            .collect()
    }

    /// Re-evaluates the export's filters into each entry's `hidden` flag, which
    /// [`Entry::anchored`] reads. Run every [`HIDDEN_REFRESH_FIXES`] fixes and on each
    /// [`Inventory::mark_removed`] (the filters cost O(48 n²), too much per fix).
    ///
    /// With hysteresis: the flag flips only after [`HIDDEN_HYSTERESIS`] evaluations in a
    /// row said so (an item at the edge of the support share went in and out of the export
    /// every few seconds). An item's first evaluation sets it at once; a removed item's flag
    /// stays as it was when it was removed.
    pub fn refresh_hidden(&mut self) {
        let shown = self.shown();
        for (e, s) in self.entries.iter_mut().zip(shown) {
            if e.removed_us.is_some() && e.hidden_judged {
                continue;
            }
            let reported = e.reported();
            let want = reported && !s;
            if !e.hidden_judged || want == e.hidden {
                e.hidden = want;
                e.hidden_votes = 0;
            } else {
                e.hidden_votes = e.hidden_votes.saturating_add(1);
                if e.hidden_votes >= HIDDEN_HYSTERESIS {
                    e.hidden = want;
                    e.hidden_votes = 0;
                }
            }
            e.hidden_judged = reported;
        }
    }

    /// Whether the export shows entry `e` given a fresh evaluation `shown_now` of its
    /// filters: by its hysteretic flag once that was judged while it was reported, else by
    /// the fresh evaluation.
    fn exported(e: &Entry, shown_now: bool) -> bool {
        if e.hidden_judged && e.reported() {
            !e.hidden
        } else {
            shown_now
        }
    }

    /// The items the export shows ([`Inventory::shown`]).
    pub fn items(&self) -> Vec<InventoryItem> {
        let shown = self.shown();
        self.entries
            .iter()
            .zip(shown)
            .filter(|(e, s)| Self::exported(e, *s))
            .map(|(e, _)| {
                let p = e.position();
                let [lat, lon, alt] = wgs84_from_enu(self.origin, [p.x, p.y, p.z]);
                let (height_m, height_sigma_m) = match median(&e.heights) {
                    Some(h) => {
                        let n = e.heights.len() as f64;
                        let var = e.heights.iter().map(|x| (x - h).powi(2)).sum::<f64>() / n;
                        // Median's standard error ≈ 1.25 σ / √n.
                        let flat = (h, 1.25 * var.sqrt() / n.sqrt());
                        let (h, s) = height_from_tops(&e.tops, flat);
                        (Some(h), Some(s))
                    }
                    None => (
                        e.prior.as_ref().and_then(|p| p.height_m),
                        e.prior.as_ref().and_then(|p| p.height_sigma_m),
                    ),
                };
                let radius_m = median(&e.radii).or(e.prior.as_ref().and_then(|p| p.radius_m));
                let kept = if e.fixes.is_empty() {
                    e.prior.as_ref().map_or(e.kept, |p| p.fixes_kept)
                } else {
                    e.kept
                };
                InventoryItem {
                    id: e.id,
                    class: e.class.clone(),
                    position_m: [p.x, p.y, p.z],
                    height_m,
                    position_sigma_m: e.sigma_m,
                    height_sigma_m,
                    radius_m,
                    fixes_kept: kept,
                    fixes_total: e.fixes_total,
                    spread_m: e.spread_m,
                    lat_deg: lat,
                    lon_deg: lon,
                    alt_m: alt,
                    first_seen_us: e.first_seen_us,
                    last_seen_us: e.last_seen_us,
                    removed_us: e.removed_us,
                    evidence: Some(e.evidence()),
                }
            })
            .collect()
    }
}

// ---------------------------------------------------------------------------------------------
// Footprint fit: where a cuboid is, from its views' box edges
// ---------------------------------------------------------------------------------------------

/// One view's box of an equipment item in its camera's normalised image coordinates
/// (`x/z`, `y/z` in the camera frame: x right, y down): what the footprint fit
/// ([`fit_footprint`]) compares its cuboid's projection with. The box-centre ray of a wide
/// object is not the ray to its axis (the silhouette's extreme corners are at different
/// depths, and the middle of two pixel columns is not the middle of their angle), so a
/// multi-view axis sits centimetres off it; the box's edges, with the camera, say where it is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxView {
    /// Device of the (fixed RGB) camera: views of one camera are taken together.
    pub camera: u16,
    /// Camera centre, site frame.
    pub origin_m: Vector3<f64>,
    /// Site → camera rotation (rows: the camera's right, down and forward axes).
    pub camera_from_site: Matrix3<f64>,
    /// Left, right, top and bottom edge, normalised coordinates.
    pub edges: [f64; 4],
    /// Per edge, the span along it (rows for the sides, columns for the top and bottom)
    /// that something nearer covers — a nearer box of the view — or everything when the
    /// frame edge cut it; `None`: nothing covers it. A modal box ends at the occluder only
    /// where it covers the silhouette's extreme point on that edge.
    pub cover: [Option<[f64; 2]>; 4],
    /// 1σ of one edge, normalised units (the detector's box-edge noise).
    pub sigma: f64,
}

/// `HOST_DEBUG_FIXES` is set: print each footprint fit (offline analysis).
fn debug_fits() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var_os("HOST_DEBUG_FIXES").is_some())
}

/// Box edges kept per camera and edge (the latest; the median of the clear ones is fitted).
const KEPT_EDGES: usize = 64;
/// Clear samples an edge needs to enter the fit (their median is then ~0.2 px).
const MIN_EDGE_SAMPLES: usize = 8;
/// Cameras with a side edge the fit needs: with two, yaw and size trade against position
/// (yard: two-camera fits were 7–20 cm off).
const MIN_FIT_CAMERAS: usize = 3;
/// Largest RMS residual (in edge σ of one box) of a fit that is used: a cuboid that does
/// not explain the edges (an odd shape, edges a missed occluder cut) leaves the axis as it was.
/// Calm's transformer with its hot bushing on top: 1.7 (noise-free edges).
const MAX_FIT_RMS: f64 = 3.0;
/// Side edges a used fit may have left out as covered ([`Entry::refit_footprint`]).
const MAX_COVERED_SIDES: usize = 1;

/// 1σ of the prior that an item's sides are its class's (median of the class's other fits),
/// metres: a site's equipment of one class is one model.
const CLASS_SIZE_SIGMA_M: f64 = 0.1;
/// Other fits of a class needed for its size prior.
const MIN_CLASS_FITS: usize = 3;

/// New box views of an item between two fits (a fit costs ~10⁴ corner projections).
const FIT_EVERY_BOXES: u32 = 32;
/// Largest share of a camera's samples of an edge whose extreme point (as the fit places
/// it) something nearer covered, for that edge to be fitted. A static neighbour in front
/// covers it in every frame its box is detected: the frames where the edge looks clear are
/// then those where the neighbour was missed, and it still cut the box (that selection put
/// the yard's fits 4–10 cm off along its rows). A parked truck whose box overlaps the edge
/// but not at its extreme point hides nothing (calm: that edge is needed).
const MAX_HIDDEN_SHARE: f64 = 0.25;

/// One camera's kept edges of an item: per edge (value, covered span).
#[derive(Debug, Clone)]
struct CameraEdges {
    camera: u16,
    origin_m: Vector3<f64>,
    camera_from_site: Matrix3<f64>,
    sigma: f64,
    samples: [Vec<(f64, Option<[f64; 2]>)>; 4],
}

impl CameraEdges {
    fn add(&mut self, b: &BoxView) {
        self.origin_m = b.origin_m;
        self.camera_from_site = b.camera_from_site;
        self.sigma = b.sigma;
        for k in 0..4 {
            if b.edges[k].is_finite() {
                let e = &mut self.samples[k];
                if e.len() >= KEPT_EDGES {
                    e.remove(0);
                }
                e.push((b.edges[k], b.cover[k]));
            }
        }
    }
}

/// Adds `boxes` to an item's per-camera edges; returns how many were added.
fn add_boxes(cams: &mut Vec<CameraEdges>, boxes: &[BoxView]) -> u32 {
    let mut n = 0;
    for b in boxes {
        let k = match cams.iter().position(|c| c.camera == b.camera) {
            Some(k) => k,
            None => {
                cams.push(CameraEdges {
                    camera: b.camera,
                    origin_m: b.origin_m,
                    camera_from_site: b.camera_from_site,
                    sigma: b.sigma,
                    samples: Default::default(),
                });
                cams.len() - 1
            }
        };
        cams[k].add(b);
        n += 1;
    }
    n
}

/// A cuboid fitted to an item's box edges.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Footprint {
    /// Centre of the footprint, site frame, metres.
    pub centre_m: [f64; 2],
    /// Yaw of its first side, radians (a rectangle: modulo π).
    pub yaw_rad: f64,
    /// Its sides, metres.
    pub size_m: [f64; 2],
    /// Top above its base, metres.
    pub height_m: f64,
    /// RMS residual in edge σ.
    pub rms: f64,
    /// Cameras whose side edges it was fitted to.
    pub cameras: usize,
    /// Side edges seen often enough but left out as covered ([`fit_targets`]).
    pub covered_sides: usize,
}

/// Parameters of the cuboid: centre x, y, yaw, the two sides, height.
type CuboidParams = [f64; 6];

/// The box `[left, right, top, bottom]` (normalised) of a cuboid with base at `base_z_m`
/// seen by `cam`, and where along each edge its extreme corner is (the row of the leftmost
/// and rightmost corners, the column of the top and bottom ones); `None` when a corner is
/// behind the camera.
fn cuboid_box(cam: &CameraEdges, p: &CuboidParams, base_z_m: f64) -> Option<([f64; 4], [f64; 4])> {
    let (s, c) = p[2].sin_cos();
    let mut b = [
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    ];
    let mut at = [0.0; 4];
    for sx in [-0.5, 0.5] {
        for sy in [-0.5, 0.5] {
            let (x, y) = (sx * p[3], sy * p[4]);
            for z in [base_z_m, base_z_m + p[5]] {
                let w = Vector3::new(p[0] + c * x - s * y, p[1] + s * x + c * y, z);
                let q = cam.camera_from_site * (w - cam.origin_m);
                if q.z <= 0.05 {
                    return None;
                }
                let (u, v) = (q.x / q.z, q.y / q.z);
                if u < b[0] {
                    (b[0], at[0]) = (u, v);
                }
                if u > b[1] {
                    (b[1], at[1]) = (u, v);
                }
                if v < b[2] {
                    (b[2], at[2]) = (v, u);
                }
                if v > b[3] {
                    (b[3], at[3]) = (v, u);
                }
            }
        }
    }
    Some((b, at))
}

/// The edges a fit compares with, `(camera, edge, median)`: without a model, each edge's
/// samples nothing covered; with one (`model`), the samples whose covered span misses the
/// model's extreme point on that edge, and only edges where at most [`MAX_HIDDEN_SHARE`] of
/// the samples had it covered.
fn fit_targets(
    cams: &[CameraEdges],
    model: Option<(&CuboidParams, f64)>,
) -> Vec<(usize, usize, f64)> {
    let mut out = Vec::new();
    for (i, c) in cams.iter().enumerate() {
        let extreme = match model {
            Some((p, z)) => match cuboid_box(c, p, z) {
                Some((_, at)) => Some(at),
                None => continue,
            },
            None => None,
        };
        for k in 0..4 {
            let samples = &c.samples[k];
            let covered = |cover: &Option<[f64; 2]>| match (cover, extreme) {
                (None, _) => false,
                (Some(_), None) => true,
                (Some(s), Some(at)) => s[0] <= at[k] && at[k] <= s[1],
            };
            let clear: Vec<f64> = samples
                .iter()
                .filter(|(_, cv)| !covered(cv))
                .map(|(v, _)| *v)
                .collect();
            let hidden = samples.len() - clear.len();
            if clear.len() < MIN_EDGE_SAMPLES
                || (model.is_some() && hidden as f64 > MAX_HIDDEN_SHARE * samples.len() as f64)
            {
                continue;
            }
            if let Some(m) = median(&clear) {
                out.push((i, k, m));
            }
        }
    }
    out
}

/// Whether `targets` hold enough to fit: [`MIN_FIT_CAMERAS`] cameras with a side edge.
fn enough_targets(targets: &[(usize, usize, f64)]) -> Option<usize> {
    let mut side_cams: Vec<usize> = targets.iter().filter(|t| t.1 < 2).map(|t| t.0).collect();
    side_cams.sort_unstable();
    side_cams.dedup();
    let sides = targets.iter().filter(|t| t.1 < 2).count();
    (side_cams.len() >= MIN_FIT_CAMERAS && sides >= 5 && targets.len() >= 8)
        .then_some(side_cams.len())
}

/// Levenberg–Marquardt over the cuboid from `start` (forward-difference Jacobian, at most
/// 25 iterations); the parameters and their cost (Σ residual², residuals in edge σ).
fn fit_cuboid(
    cams: &[CameraEdges],
    targets: &[(usize, usize, f64)],
    base_z_m: f64,
    start: CuboidParams,
    class_size_m: Option<[f64; 2]>,
) -> Option<(f64, CuboidParams)> {
    let residuals = |p: &CuboidParams| -> Option<Vec<f64>> {
        let mut boxes: Vec<Option<[f64; 4]>> = vec![None; cams.len()];
        let mut r = Vec::with_capacity(targets.len() + 2);
        for &(i, k, m) in targets {
            if boxes[i].is_none() {
                boxes[i] = Some(cuboid_box(&cams[i], p, base_z_m)?.0);
            }
            let b = boxes[i]?;
            r.push((b[k] - m) / cams[i].sigma.max(1e-6));
        }
        if let Some([long, short]) = class_size_m {
            r.push((p[3].max(p[4]) - long) / CLASS_SIZE_SIGMA_M);
            r.push((p[3].min(p[4]) - short) / CLASS_SIZE_SIGMA_M);
        }
        Some(r)
    };
    let cost = |r: &[f64]| r.iter().map(|x| x * x).sum::<f64>();
    let clamp = |p: &mut CuboidParams| {
        p[3] = p[3].abs().clamp(0.05, 4.0 * MAX_GATE_M);
        p[4] = p[4].abs().clamp(0.05, 4.0 * MAX_GATE_M);
        p[5] = p[5].clamp(0.2, 10.0);
    };
    let mut p = start;
    let mut r = residuals(&p)?;
    let mut c = cost(&r);
    let mut lambda = 1e-3;
    for _ in 0..25 {
        let mut jac = nalgebra::DMatrix::<f64>::zeros(6, r.len());
        for j in 0..6 {
            let h = if j == 2 {
                1e-4
            } else {
                1e-4 * (1.0 + p[j].abs().min(1.0))
            };
            let mut q = p;
            q[j] += h;
            let rq = residuals(&q)?;
            for (n, (a, b)) in rq.iter().zip(&r).enumerate() {
                jac[(j, n)] = (a - b) / h;
            }
        }
        let jtj = &jac * jac.transpose();
        let g = &jac * nalgebra::DVector::from_column_slice(&r);
        let mut improved = false;
        for _ in 0..6 {
            let mut a = nalgebra::SMatrix::<f64, 6, 6>::from_fn(|i, j| jtj[(i, j)]);
            for d in 0..6 {
                a[(d, d)] += lambda * (1.0 + jtj[(d, d)]);
            }
            let rhs = nalgebra::SVector::<f64, 6>::from_fn(|i, _| -g[i]);
            let Some(step) = a.cholesky().map(|ch| ch.solve(&rhs)) else {
                lambda *= 10.0;
                continue;
            };
            let mut q = p;
            for j in 0..6 {
                q[j] += step[j];
            }
            clamp(&mut q);
            if let Some(rq) = residuals(&q) {
                let cq = cost(&rq);
                if cq < c {
                    improved = c - cq > 1e-9 * c.max(1e-12);
                    (p, r, c) = (q, rq, cq);
                    lambda = (lambda / 3.0).max(1e-9);
                    break;
                }
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    Some((c, p))
}

/// Fits a cuboid (centre, yaw, sides, height; base at `base_z_m`) to each camera's box
/// edges: first to the edges nothing covered, from several yaws around `guess_m` (the
/// multi-view axis, sides `2·radius_m`, top `height_m`); then twice more from that fit, to
/// the edges whose extreme point the fit says was clear ([`fit_targets`]). `None` without
/// enough cameras. `class_size_m` (long and short side the class's other fits agree on) is
/// a prior: yaw and sides otherwise trade against the centre (yard breakers fitted 0.76 ×
/// 0.44 m at 41° sat 6–12 cm off). A rectangle's box edges are its silhouette's extreme corners, so unlike a
/// box-centre ray they hold wherever the object stands in the image and however it is turned.
fn fit_footprint(
    cams: &[CameraEdges],
    base_z_m: f64,
    guess_m: [f64; 2],
    radius_m: f64,
    height_m: f64,
    class_size_m: Option<[f64; 2]>,
) -> Option<Footprint> {
    let targets = fit_targets(cams, None);
    enough_targets(&targets)?;
    let side = (2.0 * radius_m).clamp(0.1, 2.0 * MAX_GATE_M);
    let mut best: Option<(f64, CuboidParams)> = None;
    for start in 0..6 {
        let yaw = start as f64 * std::f64::consts::PI / 6.0;
        // Half the starts elongated (a disconnector is three times as long as it is deep).
        let (l, w) = if start % 2 == 0 {
            (side, side)
        } else {
            (1.5 * side, 0.6 * side)
        };
        let p0 = [guess_m[0], guess_m[1], yaw, l, w, height_m.max(0.3)];
        if let Some((c, p)) = fit_cuboid(cams, &targets, base_z_m, p0, class_size_m) {
            if best.is_none_or(|(bc, _)| c < bc) {
                best = Some((c, p));
            }
        }
    }
    let (_, mut p) = best?;
    let mut fit = None;
    for _ in 0..2 {
        let targets = fit_targets(cams, Some((&p, base_z_m)));
        let side_cams = enough_targets(&targets)?;
        let (c, q) = fit_cuboid(cams, &targets, base_z_m, p, class_size_m)?;
        p = q;
        fit = Some((c / targets.len() as f64, side_cams));
    }
    let (ms, side_cams) = fit?;
    let final_targets = fit_targets(cams, Some((&p, base_z_m)));
    let sides_seen = cams
        .iter()
        .map(|c| {
            c.samples[..2]
                .iter()
                .filter(|e| e.len() >= MIN_EDGE_SAMPLES)
                .count()
        })
        .sum::<usize>();
    let sides_used = final_targets.iter().filter(|t| t.1 < 2).count();
    Some(Footprint {
        covered_sides: sides_seen.saturating_sub(sides_used),
        centre_m: [p[0], p[1]],
        yaw_rad: p[2].rem_euclid(std::f64::consts::PI),
        size_m: [p[3], p[4]],
        height_m: p[5],
        rms: ms.sqrt(),
        cameras: side_cams,
    })
}

/// Microseconds since the Unix epoch as RFC 3339 UTC (an export a person reads).
fn rfc3339(us: u64) -> String {
    chrono::DateTime::from_timestamp_micros(us.min(i64::MAX as u64) as i64)
        .map(|t| t.to_rfc3339_opts(chrono::SecondsFormat::Millis, true))
        .unwrap_or_default()
}

/// CSV of the inventory in the site frame (header line, one row per item).
pub fn csv_from_items(items: &[InventoryItem]) -> String {
    let mut s = String::from(
        "id,class,x_m,y_m,z_m,position_sigma_m,height_m,height_sigma_m,radius_m,fixes_kept,fixes_total,spread_m,lat_deg,lon_deg,alt_m,first_seen,last_seen,removed\n",
    );
    let opt = |v: Option<f64>| v.map(|h| format!("{h:.3}")).unwrap_or_default();
    for i in items {
        let class = i.class.replace(['"', ',', '\n'], "_");
        s.push_str(&format!(
            "{},{},{:.3},{:.3},{:.3},{:.3},{},{},{},{},{},{:.3},{:.8},{:.8},{:.3},{},{},{}\n",
            i.id,
            class,
            i.position_m[0],
            i.position_m[1],
            i.position_m[2],
            i.position_sigma_m,
            opt(i.height_m),
            opt(i.height_sigma_m),
            opt(i.radius_m),
            i.fixes_kept,
            i.fixes_total,
            i.spread_m,
            i.lat_deg,
            i.lon_deg,
            i.alt_m,
            rfc3339(i.first_seen_us),
            rfc3339(i.last_seen_us),
            i.removed_us.map(rfc3339).unwrap_or_default(),
        ));
    }
    s
}

/// GeoJSON FeatureCollection (RFC 7946: WGS84, `[lon, lat, alt]`) of the inventory.
pub fn geojson_from_items(site_id: &str, items: &[InventoryItem]) -> serde_json::Value {
    let features: Vec<serde_json::Value> = items
        .iter()
        .map(|i| {
            serde_json::json!({
                "type": "Feature",
                "id": i.id,
                "geometry": { "type": "Point", "coordinates": [i.lon_deg, i.lat_deg, i.alt_m] },
                "properties": {
                    "site": site_id,
                    "class": i.class,
                    "x_m": i.position_m[0], "y_m": i.position_m[1], "z_m": i.position_m[2],
                    "position_sigma_m": i.position_sigma_m,
                    "height_m": i.height_m,
                    "height_sigma_m": i.height_sigma_m,
                    "radius_m": i.radius_m,
                    "fixes_kept": i.fixes_kept, "fixes_total": i.fixes_total,
                    "spread_m": i.spread_m,
                    "first_seen": rfc3339(i.first_seen_us),
                    "last_seen": rfc3339(i.last_seen_us),
                    "removed": i.removed_us.map(rfc3339),
                }
            })
        })
        .collect();
    serde_json::json!({ "type": "FeatureCollection", "features": features })
}

/// Writes both exports next to each other (`<stem>.csv`, `<stem>.geojson`).
pub fn write_exports(
    site_id: &str,
    items: &[InventoryItem],
    stem: &std::path::Path,
) -> Result<(), InventoryError> {
    std::fs::write(stem.with_extension("csv"), csv_from_items(items))
        .map_err(|source| InventoryError::Write { source })?;
    std::fs::write(
        stem.with_extension("geojson"),
        geojson_from_items(site_id, items).to_string(),
    )
    .map_err(|source| InventoryError::Write { source })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn z_score_filter_drops_outliers_and_altitude_bounds_apply() {
        let mut pts: Vec<Vector3<f64>> = (0..40)
            .map(|i| Vector3::new(10.0 + 0.01 * (i % 5) as f64, 5.0, 1.0))
            .collect();
        pts.push(Vector3::new(14.0, 5.0, 1.0));
        pts.push(Vector3::new(10.0, 5.0, 90.0));
        let w = vec![1.0; pts.len()];
        let r = robust_weighted(&pts, &w, [-1.0, 30.0], 2.0).unwrap();
        assert_eq!(r.kept, 40);
        assert!((r.mean - Vector3::new(10.02, 5.0, 1.0)).norm() < 1e-9);
        // A heavier point pulls the weighted mean towards itself.
        let mut w = w;
        w[0] = 40.0;
        let r = robust_weighted(&pts, &w, [-1.0, 30.0], 2.0).unwrap();
        assert!(r.mean.x < 10.02 - 1e-3, "{:?}", r.mean);
    }

    #[test]
    fn enu_origin_maps_to_origin_and_east_is_east() {
        let o = [47.0, 8.0, 400.0];
        let g = wgs84_from_enu(o, [0.0, 0.0, 0.0]);
        assert!(
            (g[0] - 47.0).abs() < 1e-9 && (g[1] - 8.0).abs() < 1e-9 && (g[2] - 400.0).abs() < 1e-4
        );
        let e = wgs84_from_enu(o, [100.0, 0.0, 0.0]);
        // 100 m east at 47° N is 100 / ((N + h) cos φ) radians of longitude (N: prime vertical radius, h: altitude).
        let phi = 47f64.to_radians();
        let n_m = 6_378_137.0 / (1.0 - 0.006_694_38 * phi.sin().powi(2)).sqrt();
        assert!(
            (e[1] - 8.0 - (100.0 / ((n_m + 400.0) * phi.cos())).to_degrees()).abs() < 1e-8,
            "{e:?}"
        );
        assert!((e[0] - 47.0).abs() < 1e-8 && (e[2] - 400.0).abs() < 1e-3);
        let n = wgs84_from_enu(o, [0.0, 100.0, 0.0]);
        assert!((n[0] - 47.0 - 100.0 / 111_200.0).abs() < 2e-5);
    }

    fn fix(t: u64, class: &str, x: f64, y: f64, sigma: f64) -> EquipmentFix {
        EquipmentFix {
            time_us: t,
            class: class.into(),
            point_m: Vector3::new(x, y, 0.0),
            height_m: Some(2.2),
            sigma_m: sigma,
            radius_m: Some(0.3),
            bearings: Vec::new(),
            ground_seen: true,
            foot_z: None,
            cov_xy: None,
            feet: Vec::new(),
            tops: Vec::new(),
            footless: false,
            boxes: Vec::new(),
        }
    }

    #[test]
    fn fixes_merge_into_one_item_per_object() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        let mut ids = Vec::new();
        for k in 0..6 {
            let d = 0.02 * (k % 3) as f64;
            ids.push(
                inv.add_fix(&fix(k, "transformer", 5.0 + d, 5.0, 0.05))
                    .unwrap(),
            );
            ids.push(
                inv.add_fix(&fix(k, "transformer", 15.0, 5.0 - d, 0.05))
                    .unwrap(),
            );
        }
        assert!(ids.iter().step_by(2).all(|&i| i == ids[0]));
        assert!(ids.iter().skip(1).step_by(2).all(|&i| i == ids[1]));
        assert_ne!(ids[0], ids[1]);
        let items = inv.items();
        assert_eq!(items.len(), 2);
        let gj = geojson_from_items("s", &items);
        assert_eq!(gj["features"].as_array().unwrap().len(), 2);
        assert!(gj["features"][0]["properties"]["first_seen"]
            .as_str()
            .unwrap()
            .starts_with("1970-01-01T00:00:00"));
        assert_eq!(csv_from_items(&items).lines().count(), 3);
    }

    #[test]
    fn a_row_1_5_m_apart_stays_one_item_per_object() {
        // Five breakers 1.5 m apart; triangulated fixes with 5 cm noise, a few single-view
        // fixes with 0.5 m noise, interleaved. The old fixed 2 m radius made three of them.
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        let mut noise = 0.37f64;
        let mut next = || {
            noise = (noise * 9301.0 + 49297.0) % 233280.0;
            noise / 233280.0 - 0.5
        };
        for t in 0..60u64 {
            for b in 0..5 {
                let x = 10.0 + 1.5 * b as f64;
                let (sigma, amp) = if t % 10 == 3 { (0.5, 1.0) } else { (0.05, 0.1) };
                inv.add_fix(&fix(
                    t,
                    "breaker",
                    x + amp * next(),
                    4.0 + amp * next(),
                    sigma,
                ));
            }
        }
        let mut items = inv.items();
        items.sort_by(|a, b| a.position_m[0].total_cmp(&b.position_m[0]));
        assert_eq!(items.len(), 5, "{items:#?}");
        for (b, i) in items.iter().enumerate() {
            let x = 10.0 + 1.5 * b as f64;
            assert!(
                (i.position_m[0] - x).abs() < 0.05,
                "{b}: {:?}",
                i.position_m
            );
            assert!(i.position_sigma_m < 0.05);
        }
    }

    #[test]
    fn a_restart_keeps_ids_and_an_unseen_item_is_marked_removed() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        // Fixed as often as its neighbour for a while (with ten fixes against the 60 of its
        // neighbour below it would be held back by the support rule before it could be
        // marked removed).
        for t in 0..30 {
            inv.add_fix(&fix(t, "cabinet", 3.0, 3.0, 0.05));
            inv.add_fix(&fix(t, "cabinet", 6.0, 3.0, 0.05));
        }
        let before = inv.items();
        let mut again = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        again.removed_after_us = 1_000;
        // Id 7 was merged away in the earlier run: it is never given again.
        again.restore(&before, 7);
        let id = again
            .add_fix(&fix(5_000, "cabinet", 6.02, 3.0, 0.05))
            .unwrap();
        assert_eq!(id, before[1].id, "the same object keeps its id");
        let new = again
            .add_fix(&fix(5_000, "cabinet", 12.0, 3.0, 0.05))
            .unwrap();
        assert_eq!(new, 8, "new ids start above every stored one");
        // Darkness: time passes without fixes; nothing is removed without evidence.
        again.mark_removed(50_000);
        assert!(again.items().iter().all(|i| i.removed_us.is_none()));
        // The cameras keep fixing its neighbour, not it: then it is removed.
        for t in 0..60 {
            again.add_fix(&fix(50_000 + t, "cabinet", 6.0, 3.0, 0.05));
        }
        again.mark_removed(60_000);
        let items = again.items();
        let first = items.iter().find(|i| i.id == before[0].id).unwrap();
        assert_eq!(first.removed_us, Some(60_000), "not fixed since t = 29 µs");
        assert_eq!(items.iter().find(|i| i.id == id).unwrap().removed_us, None);
    }

    #[test]
    fn two_entries_inside_one_footprint_become_one() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        // A fix 0.4 m off the first: outside the 0.3 m footprint gate, so a second entry, but
        // closer than two footprints allow (0.48 m): one object, merged into the first.
        let a = inv.add_fix(&fix(0, "transformer", 5.0, 5.0, 0.02)).unwrap();
        let b = inv.add_fix(&fix(1, "transformer", 5.4, 5.0, 0.02)).unwrap();
        assert_eq!(a, b, "the fix ends in the surviving item");
        for t in 2..8 {
            inv.add_fix(&fix(t, "transformer", 5.2, 5.0, 0.02));
        }
        assert_eq!(inv.items().len(), 1, "{:#?}", inv.items());
        assert_eq!(
            inv.take_merged(),
            vec![(a + 1, a)],
            "the older, larger item survives"
        );
    }

    #[test]
    fn a_cross_pairing_is_a_ghost_and_a_far_single_view_is_its_item() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        for t in 0..6 {
            inv.add_fix(&fix(t, "breaker", 10.0, 10.0, 0.03));
            inv.add_fix(&fix(t, "breaker", 11.5, 10.0, 0.03));
        }
        let cam_a = Vector3::new(0.0, 0.0, 6.0);
        let cam_b = Vector3::new(20.0, 0.0, 6.0);
        let towards = |from: Vector3<f64>, x: f64| (Vector3::new(x, 10.0, 1.1) - from).normalize();
        // Camera A sees breaker 10.0, camera B breaker 11.5: their rays cross elsewhere.
        let mut ghost = fix(7, "breaker", 10.8, 8.7, 0.03);
        ghost.bearings = vec![(cam_a, towards(cam_a, 10.0)), (cam_b, towards(cam_b, 11.5))];
        assert_eq!(inv.add_fix(&ghost), None);
        assert_eq!(inv.ghost_fixes, 1);
        // One view of breaker 10.0 whose ground fix fell 3 m behind it (base hidden).
        let dir = towards(cam_a, 10.0);
        let behind = cam_a + dir * ((Vector3::new(10.0, 10.0, 1.1) - cam_a).norm() + 3.0);
        let mut far = fix(8, "breaker", behind.x, behind.y, 0.3);
        far.height_m = None;
        far.bearings = vec![(cam_a, dir)];
        let id = inv.add_fix(&far);
        assert_eq!(inv.items().len(), 2, "no third item: {:#?}", inv.items());
        assert_eq!(id, Some(inv.items()[0].id));
        assert_eq!(inv.bearing_only_fixes, 1);
    }

    #[test]
    fn a_fix_too_uncertain_to_tell_two_neighbours_apart_is_dropped() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        for t in 0..6 {
            inv.add_fix(&fix(t, "breaker", 10.0, 10.0, 0.03));
            inv.add_fix(&fix(t, "breaker", 11.5, 10.0, 0.03));
        }
        // Between them, 0.6 m 1σ: its 3σ holds both.
        let mut vague = fix(7, "breaker", 10.9, 10.3, 0.6);
        vague.height_m = None;
        assert_eq!(inv.add_fix(&vague), None);
        assert_eq!(inv.ambiguous_fixes, 1);
        // A sharp fix at the same place is not ambiguous: it starts an item of its own.
        assert!(inv.add_fix(&fix(8, "breaker", 10.75, 11.2, 0.03)).is_some());
        let items = inv.items();
        assert_eq!(items.len(), 2, "the new one is not reported yet");
        assert!(items.iter().all(
            |i| (i.position_m[0] - 10.0).abs() < 1e-9 || (i.position_m[0] - 11.5).abs() < 1e-9
        ));
    }

    #[test]
    fn fixes_whose_feet_disagree_move_nothing_and_make_no_item() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        for t in 0..6 {
            inv.add_fix(&fix(t, "breaker", 10.0, 10.0, 0.03));
        }
        // Crossing rays of two other objects placed 0.1 m off this one, feet metres away.
        let mut crossing = fix(7, "breaker", 10.1, 10.0, 0.03);
        crossing.foot_z = Some(3.0);
        let id = inv.add_fix(&crossing);
        assert_eq!(id, Some(inv.items()[0].id));
        assert!(
            (inv.items()[0].position_m[0] - 10.0).abs() < 1e-9,
            "it moved the item"
        );
        // A place only such fixes ever reach is not an object.
        for t in 8..20 {
            let mut g = fix(t, "breaker", 14.0, 10.0, 0.03);
            g.foot_z = Some(2.5);
            inv.add_fix(&g);
        }
        assert_eq!(
            inv.items().len(),
            1,
            "a ghost was reported: {:#?}",
            inv.items()
        );
        // While fixes whose feet agree make one.
        for t in 20..26 {
            let mut ok = fix(t, "breaker", 18.0, 10.0, 0.03);
            ok.foot_z = Some(0.4);
            inv.add_fix(&ok);
        }
        assert_eq!(inv.items().len(), 2);
    }

    #[test]
    fn a_fix_without_a_seen_foot_only_confirms_an_item_along_its_view() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        for t in 0..6 {
            inv.add_fix(&fix(t, "breaker", 10.0, 10.0, 0.03));
        }
        let cam = Vector3::new(0.0, 0.0, 6.0);
        let at = |x: f64, y: f64| (Vector3::new(x, y, 1.1) - cam).normalize();
        // Its box ended at an occluder: the ground fix fell 2 m behind the item.
        let dir = at(10.0, 10.0);
        let behind = cam + dir * ((Vector3::new(10.0, 10.0, 1.1) - cam).norm() + 2.0);
        let mut hidden = fix(7, "breaker", behind.x, behind.y, 0.3);
        hidden.height_m = None;
        hidden.ground_seen = false;
        hidden.bearings = vec![(cam, dir)];
        assert_eq!(inv.add_fix(&hidden), Some(inv.items()[0].id));
        // Looking where nothing is known, it places nothing.
        let mut elsewhere = hidden.clone();
        elsewhere.point_m = Vector3::new(20.0, 4.0, 0.0);
        elsewhere.bearings = vec![(cam, at(20.0, 4.0))];
        assert_eq!(inv.add_fix(&elsewhere), None);
        assert_eq!(inv.rangeless_fixes, 1);
        assert_eq!(inv.items().len(), 1);
    }

    /// Six fixes of an anchored breaker at `(x, y)` from `t`.
    fn anchor(inv: &mut Inventory, t: u64, x: f64, y: f64) {
        for k in 0..6 {
            inv.add_fix(&fix(t + k, "breaker", x, y, 0.03));
        }
    }

    #[test]
    fn a_sharp_fix_is_ambiguous_only_along_its_long_axis() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        anchor(&mut inv, 0, 10.0, 10.0);
        anchor(&mut inv, 0, 11.5, 10.0);
        // 0.9 m north of the first breaker: with one σ of 0.7 m in every direction both are
        // in its 3σ and the second (1.73 m) is less than twice as far: dropped.
        let mut vague = fix(10, "breaker", 10.02, 10.9, 0.7);
        vague.height_m = None;
        assert_eq!(inv.add_fix(&vague), None);
        assert_eq!(inv.ambiguous_fixes, 1);
        // The same fix sharp east–west (6 cm) and long north–south (0.7 m): the second
        // breaker is 24σ away across its sharp axis, so nothing is ambiguous.
        let mut sharp = vague.clone();
        sharp.cov_xy = Some(Matrix2::new(0.06f64.powi(2), 0.0, 0.0, 0.7f64.powi(2)));
        let second = inv.items()[1].id;
        let id = inv.add_fix(&sharp);
        assert_eq!(inv.ambiguous_fixes, 1, "counted ambiguous again");
        assert!(id.is_some() && id != Some(second), "{id:?}");
        // Long along the row instead: both stay candidates, and it is dropped.
        let mut along = vague.clone();
        along.point_m = Vector3::new(10.75, 10.05, 0.0);
        along.cov_xy = Some(Matrix2::new(0.7f64.powi(2), 0.0, 0.0, 0.06f64.powi(2)));
        assert_eq!(inv.add_fix(&along), None);
        assert_eq!(inv.ambiguous_fixes, 2);
    }

    /// A fix at `at` of views from `cams` aimed at `targets` (box-centre rays at 1.1 m),
    /// each with its seen foot at its own target (σ 0.3 m), from a 6 m mast.
    fn crossing(
        t: u64,
        at: (f64, f64),
        cams: &[(f64, f64)],
        targets: &[(f64, f64)],
    ) -> EquipmentFix {
        let mut f = fix(t, "breaker", at.0, at.1, 0.05);
        f.bearings = cams
            .iter()
            .zip(targets)
            .map(|(c, g)| {
                let o = Vector3::new(c.0, c.1, 6.0);
                (o, (Vector3::new(g.0, g.1, 1.1) - o).normalize())
            })
            .collect();
        f.feet = cams
            .iter()
            .zip(targets)
            .enumerate()
            .map(|(b, (c, g))| FootView {
                bearing: b,
                ground_m: Vector3::new(g.0, g.1, 0.0),
                along: Vector3::new(g.0 - c.0, g.1 - c.1, 0.0).normalize(),
                sigma_m: 0.3,
                range_per_height: 3.0,
            })
            .collect();
        f
    }

    #[test]
    fn an_item_on_a_plinth_keeps_its_feet_beyond_it() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        // A breaker at (10, 10) on a 0.5 m plinth its boxes do not show, with neighbours
        // 1.5 m north, east and west. At range/height 3 each view's foot lands 1.5 m beyond
        // it: at the neighbour behind it along that view.
        anchor(&mut inv, 0, 10.0, 11.5);
        anchor(&mut inv, 0, 11.5, 10.0);
        anchor(&mut inv, 0, 8.5, 10.0);
        let cams = [(10.0, -8.0), (-8.0, 10.0), (28.0, 10.0)];
        let feet = [(10.0, 11.5), (11.5, 10.0), (8.5, 10.0)];
        let plinth = |t| {
            let mut f = crossing(t, (10.0, 10.0), &cams, &feet);
            f.foot_z = feet_disagreement_z(&f.point_m, &f.feet, f.radius_m);
            f
        };
        // Its feet agree up to the shared shift (a 0.1 m prior said 2.5 σ: rejected).
        let z = plinth(10).foot_z.unwrap();
        assert!(z < MAX_FOOT_Z, "{z}");
        for t in 10..20 {
            assert!(inv.add_fix(&plinth(t)).is_some(), "dropped as a pairing");
        }
        assert_eq!(inv.ghost_fixes, 0);
        let items = inv.items();
        assert_eq!(items.len(), 4, "{items:#?}");
        let k = inv
            .entries
            .iter()
            .position(|e| (e.robust.xy() - Vector3::new(10.0, 10.0, 0.0).xy()).norm() < 1e-6)
            .expect("the breaker on the plinth");
        let d = inv.entries[k].ground_offset_m;
        assert!((d - 0.5).abs() < 0.05, "its offset reads the plinth: {d}");
        assert!(!inv.feet_stand_elsewhere(k));
        // Feet all in front of a point (the items before it) are no pit: still a pairing.
        assert!(
            (ground_offset_m(&Vector3::new(10.0, 10.0, 0.0), &plinth(30).feet) - 0.48).abs() < 0.01
        );
        let mut sunk = plinth(30);
        for f in &mut sunk.feet {
            f.ground_m -= f.along * 3.0;
        }
        assert_eq!(
            ground_offset_m(&sunk.point_m, &sunk.feet),
            -GROUND_SINK_SIGMA_M
        );
    }

    #[test]
    fn the_export_flag_has_hysteresis_and_a_hidden_item_is_removed_unseen() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        inv.removed_after_us = 1_000;
        // Three breakers fixed all along and a fourth fixed rarely: it is below the support
        // share of its class.
        for t in 0..100 {
            for x in [10.0, 12.0, 14.0] {
                inv.add_fix(&fix(t, "breaker", x, 10.0, 0.03));
            }
            if t % 12 == 0 {
                inv.add_fix(&fix(t, "breaker", 16.0, 10.0, 0.03));
            }
        }
        inv.refresh_hidden();
        let k = inv
            .entries
            .iter()
            .position(|e| e.robust.x > 15.0)
            .expect("the fourth");
        assert!(inv.entries[k].hidden);
        // A burst of its fixes puts it above the share: one evaluation does not show it,
        // the second does.
        for t in 100..140 {
            // (No evaluation on the way: they are counted below.)
            inv.since_refresh = 0;
            inv.add_fix(&fix(t, "breaker", 16.0, 10.0, 0.03));
        }
        assert!(inv.shown()[k], "its filters pass now");
        inv.refresh_hidden();
        assert_eq!(inv.items().len(), 3, "one evaluation is no flip");
        inv.refresh_hidden();
        assert_eq!(inv.items().len(), 4, "two are");
        // Hidden again, then gone while the others keep being fixed: it is marked removed
        // (the rule ran on it) and stays out of the export.
        for t in 140..600 {
            for x in [10.0, 12.0, 14.0] {
                inv.add_fix(&fix(t, "breaker", x, 10.0, 0.03));
            }
        }
        inv.refresh_hidden();
        inv.refresh_hidden();
        assert!(inv.entries[k].hidden);
        inv.mark_removed(10_000_000);
        assert!(
            inv.entries[k].removed_us.is_some(),
            "removal runs on hidden items"
        );
        inv.refresh_hidden();
        inv.refresh_hidden();
        assert_eq!(inv.items().len(), 3, "{:#?}", inv.items());
        assert!(inv.items().iter().all(|i| i.removed_us.is_none()));
    }

    #[test]
    fn an_item_back_after_a_long_absence_is_judged_by_its_recent_placements() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        // A short window so the test runs quickly (a site's is 50 000 class fixes).
        inv.support_window_fixes = 3_000.0;
        let round = |inv: &mut Inventory, t: u64, with_x: bool| {
            for x in [10.0, 12.0, 14.0] {
                inv.add_fix(&fix(t, "breaker", x, 10.0, 0.03));
            }
            if with_x {
                inv.add_fix(&fix(t, "breaker", 16.0, 10.0, 0.03));
            }
        };
        for t in 0..200 {
            round(&mut inv, t, true);
        }
        // Away for 24 000 fixes of its class (eight windows: weeks at a site's), then back.
        for t in 200..8_200 {
            round(&mut inv, t, false);
        }
        let k = inv
            .entries
            .iter()
            .position(|e| e.robust.x > 15.0)
            .expect("it");
        let mut back = None;
        for t in 8_200..10_200 {
            round(&mut inv, t, true);
            if inv.shown()[k] {
                back = Some(t - 8_200);
                break;
            }
        }
        // Shown again after ~0.2 × (1/3) × the window of fixes of its own, whatever the
        // absence.
        let back = back.expect("shown again");
        assert!((100..400).contains(&back), "{back}");
        // Its share over every class fix since its first was still far below the bar.
        let e = &inv.entries[k];
        let since = inv.class_fixes["breaker"] - e.class_fixes_at_first.unwrap_or(0);
        assert!(f64::from(e.placed) / (since as f64) < 0.2 / 3.0 / 2.0);
    }

    #[test]
    fn a_plinth_items_ground_offset_survives_a_restart() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        // The breaker on a 0.5 m plinth of the test above, its neighbours anchored.
        anchor(&mut inv, 0, 10.0, 11.5);
        anchor(&mut inv, 0, 11.5, 10.0);
        anchor(&mut inv, 0, 8.5, 10.0);
        let cams = [(10.0, -8.0), (-8.0, 10.0), (28.0, 10.0)];
        let feet = [(10.0, 11.5), (11.5, 10.0), (8.5, 10.0)];
        for t in 10..40 {
            let mut f = crossing(t, (10.0, 10.0), &cams, &feet);
            f.foot_z = feet_disagreement_z(&f.point_m, &f.feet, f.radius_m);
            inv.add_fix(&f);
        }
        let stored = inv.items();
        assert_eq!(stored.len(), 4);
        let on_plinth = |items: &[InventoryItem]| {
            items
                .iter()
                .find(|i| {
                    (i.position_m[0] - 10.0).abs() < 0.01 && (i.position_m[1] - 10.0).abs() < 0.01
                })
                .cloned()
                .expect("the breaker on the plinth")
        };
        let d = on_plinth(&stored).evidence.and_then(|e| e.ground_offset_m);
        assert!(d.is_some_and(|d| (d - 0.5).abs() < 0.05), "stored {d:?}");
        // After a restart two views see it (the third camera is down): their feet stand
        // 1.5 m beyond it, at its neighbours, unless its δ is known.
        let two_views = |t| {
            let mut f = crossing(t, (10.0, 10.0), &cams[..2], &feet[..2]);
            f.foot_z = feet_disagreement_z(&f.point_m, &f.feet, f.radius_m);
            f
        };
        let restarted = |rows: &[InventoryItem]| {
            let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
            inv.restore(rows, 10);
            for t in 100..120 {
                inv.add_fix(&two_views(t));
            }
            inv
        };
        let inv = restarted(&stored);
        assert_eq!(inv.ghost_fixes, 0, "its two views are its own");
        let id = on_plinth(&stored).id;
        let e = inv.entries.iter().find(|e| e.id == id).expect("restored");
        assert!(e.placed > on_plinth(&stored).evidence.map_or(0, |v| v.placed));
        // A row without the stored δ (an older database): the same views read as pairings.
        let mut old = stored.clone();
        for i in &mut old {
            if let Some(ev) = &mut i.evidence {
                ev.ground_offset_m = None;
            }
        }
        assert!(restarted(&old).ghost_fixes > 0);
    }

    #[test]
    fn a_merge_keeps_the_survivors_ground_offset() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        // A real breaker fixed all along with its feet at itself, and a ghost 0.2 m off
        // whose feet all lie 1.5 m beyond it (where neighbours' rays cross), fixed in other
        // frame sets: they merge into the real one, which keeps its own feet and δ ≈ 0.
        let cams = [(10.0, -8.0), (-8.0, 10.0), (28.0, 10.0)];
        for t in 0..30 {
            let mut f = crossing(
                2 * t,
                (10.0, 10.0),
                &cams,
                &[(10.0, 10.0), (10.0, 10.0), (10.0, 10.0)],
            );
            f.foot_z = feet_disagreement_z(&f.point_m, &f.feet, f.radius_m);
            inv.add_fix(&f);
        }
        let mut ghost = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        for t in 0..10 {
            let mut f = crossing(
                2 * t + 1,
                (10.2, 10.0),
                &cams,
                &[(10.2, 11.5), (11.7, 10.0), (8.7, 10.0)],
            );
            f.foot_z = feet_disagreement_z(&f.point_m, &f.feet, f.radius_m);
            ghost.add_fix(&f);
        }
        assert!(
            ghost.entries[0].ground_offset_m > 0.3,
            "the ghost reads a plinth"
        );
        let mut g = ghost.entries.remove(0);
        g.id = 99;
        inv.entries.push(g);
        let k = inv.entries.len() - 1;
        let survivor = inv.merge_overlapping(k);
        assert_eq!(inv.entries.len(), 1);
        assert_eq!(survivor, inv.entries[0].id);
        let e = &inv.entries[0];
        assert!(e.ground_offset_m.abs() < 0.05, "δ {}", e.ground_offset_m);
        assert!(e
            .feet_log
            .iter()
            .all(|(_, f)| (f.ground_m.xy() - Vector3::new(10.0, 10.0, 0.0).xy()).norm() < 1e-6));
    }

    #[test]
    fn a_fix_its_feet_reject_is_no_evidence_for_removing_its_neighbours() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        inv.removed_after_us = 1_000;
        for t in 0..20 {
            let mut a = fix(t, "breaker", 10.0, 10.0, 0.03);
            a.foot_z = Some(0.4);
            inv.add_fix(&a);
            inv.add_fix(&fix(t, "breaker", 12.0, 10.0, 0.03));
        }
        // Then only fixes of the first whose feet disagree (crossing rays through it, a
        // plinth): they refresh nothing, so they are not the class seeing past either item
        // (they were: 40 + 50 class fixes, 40 needed, and both would be marked removed).
        for t in 0..50 {
            let mut f = fix(10_000 + t, "breaker", 10.0, 10.0, 0.03);
            f.foot_z = Some(3.0);
            inv.add_fix(&f);
        }
        inv.mark_removed(1_000_000);
        let items = inv.items();
        assert_eq!(items.len(), 2, "{items:#?}");
        assert!(items.iter().all(|i| i.removed_us.is_none()), "{items:#?}");
    }

    #[test]
    fn a_hidden_item_explains_nothing_and_comes_back_hidden_after_a_restart() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        // A stray placed six times in the first seconds, three breakers fixed all along.
        for t in 0..6 {
            inv.add_fix(&fix(t, "breaker", 14.3, 10.5, 0.05));
        }
        let stray = inv.items()[0].clone();
        for t in 0..40 {
            for x in [10.0, 12.0, 16.0] {
                inv.add_fix(&fix(t, "breaker", x, 10.0, 0.05));
            }
        }
        inv.mark_removed(41);
        assert!(inv.items().iter().all(|i| i.id != stray.id));
        // A view through it with no seen foot: a shown item would take it as a sighting.
        let cam = Vector3::new(14.3, 0.0, 6.0);
        let dir = (Vector3::new(14.3, 10.5, 1.1) - cam).normalize();
        let mut hidden_base = fix(50, "breaker", 14.3, 12.0, 0.3);
        hidden_base.ground_seen = false;
        hidden_base.bearings = vec![(cam, dir)];
        assert_eq!(
            inv.add_fix(&hidden_base),
            None,
            "the hidden stray explained it"
        );
        assert_eq!(inv.rangeless_fixes, 1);
        // Its row, written while it was shown, comes back after a restart judged by its
        // stored counters against its class's: still hidden, explaining nothing.
        let mut stored = inv.items();
        stored.push(stray.clone());
        let mut again = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        again.restore(&stored, 99);
        again.refresh_hidden();
        let back = again.items();
        assert_eq!(back.len(), 3, "{back:#?}");
        assert!(back.iter().all(|i| i.id != stray.id));
        hidden_base.time_us = 60;
        assert_eq!(again.add_fix(&hidden_base), None);
        // The real rows come back with their counters.
        let first = back.iter().find(|i| i.position_m[0] == 10.0).unwrap();
        assert_eq!(first.evidence.map(|e| e.placed), Some(40));
    }

    #[test]
    fn a_fix_whose_feet_stand_at_other_items_is_a_ghost_even_if_made_first() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        // Two views, of breakers at (10, 10) and (11.5, 10), whose rays meet at (10.75, 10.9),
        // and a third aimed at that point (no foot): fixes made before the breakers are known.
        let cams = [(0.0, 0.0), (20.0, 0.0), (10.75, 30.0)];
        let targets = [(10.0, 10.0), (11.5, 10.0), (10.75, 10.9)];
        let ghost = |t| {
            let mut f = crossing(t, (10.75, 10.9), &cams, &targets);
            f.feet.truncate(2);
            f
        };
        for t in 0..6 {
            inv.add_fix(&ghost(t));
        }
        assert_eq!(inv.items().len(), 1, "made first, it is an item for now");
        anchor(&mut inv, 10, 10.0, 10.0);
        anchor(&mut inv, 10, 11.5, 10.0);
        // The export's flag flips after two evaluations that agree (hysteresis).
        inv.refresh_hidden();
        inv.refresh_hidden();
        let items = inv.items();
        assert_eq!(items.len(), 2, "its feet stand at the breakers: {items:#?}");
        assert!(items.iter().all(|i| (i.position_m[1] - 10.0).abs() < 1e-9));
        // Fixes like it now move nothing.
        let ghosts = inv.ghost_fixes;
        assert!(inv.add_fix(&ghost(20)).is_some_and(|id| id != items[0].id));
        assert_eq!(inv.ghost_fixes, ghosts + 1);
        // A true object there, its two feet at itself, is kept.
        let mut inv2 = inv.clone();
        let here = [(10.75, 10.9), (10.75, 10.9), (10.75, 10.9)];
        for t in 30..40 {
            let mut f = crossing(t, (10.75, 10.9), &cams, &here);
            f.feet.truncate(2);
            inv2.add_fix(&f);
        }
        inv2.refresh_hidden();
        inv2.refresh_hidden();
        assert_eq!(inv2.items().len(), 3, "{:#?}", inv2.items());
    }

    #[test]
    fn an_item_placed_far_less_often_than_its_class_is_not_reported() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        // A stray placed six times in the first seconds, three breakers fixed all along.
        for t in 0..6 {
            inv.add_fix(&fix(t, "breaker", 14.3, 10.5, 0.05));
        }
        assert_eq!(inv.items().len(), 1, "alone, it is an item");
        for t in 0..40 {
            for x in [10.0, 12.0, 16.0] {
                inv.add_fix(&fix(t, "breaker", x, 10.0, 0.05));
            }
        }
        let items = inv.items();
        assert_eq!(items.len(), 3, "{items:#?}");
        assert!(items.iter().all(|i| i.position_m[0] != 14.3));
        // Its row, written while it was reported, comes back unconfirmed after a restart
        // (its id kept for that place); the others come back as they were.
        let mut again = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        let mut stored = items.clone();
        stored.push(InventoryItem {
            id: 99,
            position_m: [14.3, 10.5, 0.0],
            fixes_kept: 6,
            fixes_total: 6,
            ..items[0].clone()
        });
        again.restore(&stored, 99);
        let back = again.items();
        assert_eq!(back.len(), 3, "{back:#?}");
        assert!(back.iter().all(|i| i.id != 99));
        // Hours after the restart (no fix of it yet), the unconfirmed row is still kept: its
        // id is not forgotten as a stray's.
        again.mark_removed(stored[3].last_seen_us + 3 * UNREPORTED_TTL_US);
        assert!(again.entries.iter().any(|e| e.id == 99));
    }

    #[test]
    fn an_item_installed_late_is_judged_by_its_fixes_since_then() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        // Three breakers fixed for a long time, then a fourth installed beside them and
        // fixed as often as they are from then on.
        for t in 0..400 {
            for x in [10.0, 12.0, 16.0] {
                inv.add_fix(&fix(t, "breaker", x, 10.0, 0.05));
            }
        }
        for t in 400..440 {
            for x in [10.0, 12.0, 16.0, 19.0] {
                inv.add_fix(&fix(t, "breaker", x, 10.0, 0.05));
            }
        }
        let items = inv.items();
        assert_eq!(items.len(), 4, "{items:#?}");
        assert!(items.iter().any(|i| (i.position_m[0] - 19.0).abs() < 0.1));
    }

    #[test]
    fn an_object_with_known_items_along_every_view_is_kept_when_its_feet_are_its_own() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        // The bay's centre breaker (16, 14): the view from (0, 0) passes (20, 17.5) behind
        // it, the view from (32, 0) passes (12, 17.5) behind it.
        anchor(&mut inv, 0, 20.0, 17.5);
        anchor(&mut inv, 0, 12.0, 17.5);
        let cams = [(0.0, 0.0), (32.0, 0.0)];
        let mut f = crossing(10, (16.0, 14.0), &cams, &[(16.0, 14.0), (16.0, 14.0)]);
        // Rays aimed through the centre breaker at 1.1 m pass the far ones at about 0.8 m.
        assert!(
            inv.add_fix(&f).is_some(),
            "its feet are at it: not a pairing"
        );
        assert_eq!(inv.ghost_fixes, 0);
        // Without feet the same views look at the two known items: a pairing.
        f.feet.clear();
        f.time_us = 11;
        f.point_m = Vector3::new(16.0, 14.3, 0.0);
        assert_eq!(inv.add_fix(&f), None);
        assert_eq!(inv.ghost_fixes, 1);
    }

    #[test]
    fn an_item_mostly_single_views_placed_behind_a_known_one_is_its_shadow() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        let cam = Vector3::new(0.0, 0.0, 6.0);
        let dir = (Vector3::new(10.0, 10.0, 1.1) - cam).normalize();
        // Made before the breaker at (10, 10) was known: two fixes of two views, then one
        // camera whose view of that breaker (base hidden) lands 3 m behind it.
        let behind: Vector3<f64> = cam + dir * ((Vector3::new(10.0, 10.0, 1.1) - cam).norm() + 3.0);
        let single = |t: u64| {
            let mut f = fix(t, "breaker", behind.x, behind.y, 0.8);
            f.height_m = None;
            f.bearings = vec![(cam, dir)];
            f
        };
        inv.add_fix(&fix(0, "breaker", behind.x, behind.y, 0.1));
        inv.add_fix(&fix(1, "breaker", behind.x, behind.y, 0.1));
        for t in 2..12 {
            inv.add_fix(&single(t));
        }
        assert_eq!(inv.items().len(), 1, "alone it is an item");
        anchor(&mut inv, 20, 10.0, 10.0);
        for t in 30..36 {
            inv.add_fix(&fix(t, "breaker", 10.0, 10.0, 0.03));
        }
        let items = inv.items();
        assert_eq!(items.len(), 1, "{items:#?}");
        assert!((items[0].position_m[0] - 10.0).abs() < 1e-9);
    }

    #[test]
    fn an_item_no_view_saw_the_foot_of_is_not_reported() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        for t in 0..10 {
            let mut f = fix(t, "breaker", 25.0, 13.6, 0.05);
            f.footless = true;
            inv.add_fix(&f);
        }
        assert!(inv.items().is_empty(), "{:#?}", inv.items());
        for t in 10..12 {
            inv.add_fix(&fix(t, "breaker", 25.0, 13.6, 0.05));
        }
        assert_eq!(inv.items().len(), 1, "two fixes with a seen foot anchor it");
    }

    #[test]
    fn feet_shifted_alike_by_a_ground_error_agree_and_scattered_feet_do_not() {
        let p = Vector3::new(10.0, 10.0, 0.0);
        // Four views from the corners of a 20 m square; σ 0.3 m, range/height 2.4.
        let dirs = [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)];
        let feet = |off: &[f64]| -> Vec<FootView> {
            dirs.iter()
                .zip(off)
                .enumerate()
                .map(|(b, (d, o))| {
                    let a = Vector3::new(d.0, d.1, 0.0).normalize();
                    FootView {
                        bearing: b,
                        ground_m: p + a * *o,
                        along: a,
                        sigma_m: 0.3,
                        range_per_height: 2.4,
                    }
                })
                .collect()
        };
        // A plinth 0.25 m high under it moves every foot 0.6 m away from its camera: 2σ off
        // the fix each (the old median test said 2.0), but alike.
        let plinth = feet_disagreement_z(&p, &feet(&[0.6; 4]), Some(0.3)).unwrap();
        assert!(plinth < MAX_FOOT_Z, "{plinth}");
        // The same sizes of offset each way (each view at a different neighbour): rejected.
        let scattered = feet_disagreement_z(&p, &feet(&[0.6, -0.6, 0.6, -0.6]), Some(0.3)).unwrap();
        assert!(scattered > MAX_FOOT_Z, "{scattered}");
        assert!((scattered - 2.0).abs() < 1e-9, "{scattered}");
        // A transformer's feet are not tested, nor a fix without a seen foot.
        assert_eq!(feet_disagreement_z(&p, &feet(&[3.0; 4]), Some(1.3)), None);
        assert_eq!(feet_disagreement_z(&p, &[], Some(0.3)), None);
    }

    /// Top edges of an object at the origin seen from four masts (6 m) at `ranges`, its top
    /// grazed at `grazed(u)` beyond the axis along the view `u` and height `h`.
    fn tops(ranges: &[f64], h: f64, r: f64, grazed: &dyn Fn(Vector3<f64>) -> f64) -> Vec<TopView> {
        let dirs = [(1.0, 0.3), (-0.4, 1.0), (-1.0, -0.2), (0.2, -1.0)];
        let mut out = Vec::new();
        for k in 0..40 {
            let (d, range) = (dirs[k % 4], ranges[k % 4]);
            let along = Vector3::new(d.0, d.1, 0.0).normalize();
            let s = grazed(along);
            let slope = (6.0 - h) / (range + s);
            out.push(TopView {
                origin_m: -along * range + Vector3::z() * 6.0,
                along,
                at_axis_m: h + slope * s + 0.01 * ((k * 7 % 5) as f64 - 2.0),
                slope,
                radius_m: r,
            });
        }
        out
    }

    #[test]
    fn heights_of_flat_and_peaked_tops_are_both_read() {
        let ranges = [12.0, 20.0, 28.0, 35.0];
        // A flat top 2.4 m high, grazed at its far edge 1.3 m beyond the axis: flat.
        let flat = tops(&ranges, 2.4, 1.3, &|_| 1.3);
        let mean = flat
            .iter()
            .map(|t| t.at_axis_m - t.slope * 1.3)
            .sum::<f64>()
            / 40.0;
        let (h, _) = height_from_tops(&flat, (mean, 0.01));
        assert!((h - 2.4).abs() < 0.01, "{h}");
        // A bushing 0.6 m east of the axis at 3.1 m: every view grazes it; the flat model
        // reads it low from most sides, the fit finds it.
        let bushing = Vector3::new(0.6, 0.0, 0.0);
        let peaked = tops(&ranges, 3.1, 1.3, &|u| u.dot(&bushing));
        let mut f: Vec<f64> = peaked.iter().map(|t| t.at_axis_m - t.slope * 1.3).collect();
        f.sort_by(f64::total_cmp);
        let flat_reading = f[f.len() / 2];
        assert!(flat_reading < 3.0, "{flat_reading}");
        let (h, sigma) = height_from_tops(&peaked, (flat_reading, 0.01));
        assert!((h - 3.1).abs() < 0.02, "{h}");
        assert!(sigma > 0.0 && sigma < 0.05, "{sigma}");
        // Seen from two cameras only, the offset is not determined: the flat reading stays.
        let two: Vec<TopView> = peaked.iter().step_by(2).copied().collect();
        assert_eq!(height_from_tops(&two, (flat_reading, 0.01)).0, flat_reading);
    }

    #[test]
    fn items_fixed_in_one_frame_set_are_never_merged() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        // Two cabinets side by side 0.45 m apart (closer than 80 % of their radii sum, 0.48).
        for t in 0..8 {
            inv.add_fix(&fix(t, "cabinet", 3.0, 3.0, 0.02));
            inv.add_fix(&fix(t, "cabinet", 3.45, 3.0, 0.02));
        }
        assert_eq!(inv.items().len(), 2, "{:#?}", inv.items());
    }

    #[test]
    fn a_row_from_an_old_database_is_unconfirmed_until_fixed() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        for t in 0..6 {
            inv.add_fix(&fix(t, "breaker", 3.0, 3.0, 0.03));
        }
        let mut old = inv.items();
        old[0].position_sigma_m = 0.0; // a row written before stable ids: no σ column
        let mut again = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        again.restore(&old, old[0].id);
        assert!(again.items().is_empty(), "not reported before fresh fixes");
        let mut id = None;
        for t in 10..16 {
            id = again.add_fix(&fix(t, "breaker", 3.02, 3.0, 0.03));
        }
        assert_eq!(id, Some(old[0].id), "the same place keeps its old id");
        assert_eq!(again.items().len(), 1);
    }
    /// A camera of a corner mast (6 m) looking at the ground at (20, 15), as hil-sim's
    /// `corners` layout places them: its centre and site → camera rotation.
    fn corner_camera(x: f64, y: f64) -> (Vector3<f64>, Matrix3<f64>) {
        let eye = Vector3::new(x, y, 6.0);
        let f = (Vector3::new(20.0, 15.0, 0.0) - eye).normalize();
        let r = f.cross(&Vector3::z()).normalize();
        let d = f.cross(&r);
        (
            eye,
            Matrix3::from_rows(&[r.transpose(), d.transpose(), f.transpose()]),
        )
    }

    /// The corners of a cuboid `size` (x, y, z) at `centre` turned by `yaw`, plus `extra`.
    pub(super) fn cuboid_points(centre: (f64, f64), size: [f64; 3], yaw: f64) -> Vec<Vector3<f64>> {
        let (s, c) = yaw.sin_cos();
        let mut out = Vec::new();
        for sx in [-0.5, 0.5] {
            for sy in [-0.5, 0.5] {
                for z in [0.0, size[2]] {
                    let (x, y) = (sx * size[0], sy * size[1]);
                    out.push(Vector3::new(
                        centre.0 + c * x - s * y,
                        centre.1 + s * x + c * y,
                        z,
                    ));
                }
            }
        }
        out
    }

    /// Points around a cylinder of `radius` and `height` standing at `centre` (a tank).
    pub(super) fn cylinder_points(
        centre: (f64, f64),
        radius: f64,
        height: f64,
    ) -> Vec<Vector3<f64>> {
        (0..72)
            .flat_map(|k| {
                let a = k as f64 * std::f64::consts::TAU / 72.0;
                [0.0, height].map(|z| {
                    Vector3::new(centre.0 + radius * a.cos(), centre.1 + radius * a.sin(), z)
                })
            })
            .collect()
    }

    /// The box views of `points` (their image bounds) from the four corner cameras of a
    /// 40 × 30 m plot 2 m outside it, each edge shifted by `noise(camera, edge, k)` for
    /// the k-th of `n` frames.
    pub(super) fn corner_boxes(
        points: &[Vector3<f64>],
        n: usize,
        noise: impl Fn(usize, usize, usize) -> f64,
    ) -> Vec<Vec<BoxView>> {
        let cams = [(-2.0, -2.0), (42.0, 32.0), (42.0, -2.0), (-2.0, 32.0)];
        (0..n)
            .map(|k| {
                cams.iter()
                    .enumerate()
                    .map(|(ci, &(x, y))| {
                        let (o, r) = corner_camera(x, y);
                        let mut e = [
                            f64::INFINITY,
                            f64::NEG_INFINITY,
                            f64::INFINITY,
                            f64::NEG_INFINITY,
                        ];
                        for p in points {
                            let q = r * (p - o);
                            let (u, v) = (q.x / q.z, q.y / q.z);
                            e = [e[0].min(u), e[1].max(u), e[2].min(v), e[3].max(v)];
                        }
                        for (j, v) in e.iter_mut().enumerate() {
                            *v += noise(ci, j, k);
                        }
                        BoxView {
                            camera: ci as u16 + 1,
                            origin_m: o,
                            camera_from_site: r,
                            edges: e,
                            cover: [None; 4],
                            sigma: 0.0016,
                        }
                    })
                    .collect()
            })
            .collect()
    }

    /// Where the vertical planes through the box-centre rays of `boxes` meet (least squares,
    /// weights 1 / range², as the multi-view axis does): the axis without a footprint model.
    pub(super) fn centre_ray_axis(boxes: &[BoxView], at: (f64, f64)) -> Vector2<f64> {
        let mut a = Matrix2::zeros();
        let mut b = Vector2::zeros();
        for bv in boxes {
            let d = bv.camera_from_site.transpose()
                * Vector3::new(
                    (bv.edges[0] + bv.edges[1]) / 2.0,
                    (bv.edges[2] + bv.edges[3]) / 2.0,
                    1.0,
                );
            let h = Vector2::new(d.x, d.y).normalize();
            let n = Vector2::new(-h.y, h.x);
            let range = (Vector2::new(at.0, at.1) - bv.origin_m.xy()).norm();
            let info = n * n.transpose() / (range * range);
            a += info;
            b += info * bv.origin_m.xy();
        }
        a.try_inverse().expect("planes that meet") * b
    }

    /// The multi-view axis of [`centre_ray_axis`], but through the middle *angle* of the two
    /// side columns on the middle row, as the rays stage now makes every box-centre ray
    /// ([`crate::fusion::geom::ViewGeom::box_centre_ray`]).
    pub(super) fn mid_angle_axis(boxes: &[BoxView], at: (f64, f64)) -> Vector2<f64> {
        let mid: Vec<BoxView> = boxes
            .iter()
            .map(|b| {
                let v = (b.edges[2] + b.edges[3]) / 2.0;
                let ray = |u: f64| Vector3::new(u, v, 1.0).normalize();
                let d = ray(b.edges[0]) + ray(b.edges[1]);
                let u = d.x / d.z;
                let mut m = *b;
                m.edges[0] = u;
                m.edges[1] = u;
                m
            })
            .collect();
        centre_ray_axis(&mid, at)
    }

    #[test]
    fn mid_angle_rays_place_wide_items_nearer_than_mid_column_rays_over_the_plot() {
        // Noise-free boxes of the four corner cameras, transformers (2.6 × 1.8 × 2.4 m) at
        // five yaws, a tank and a breaker, at 30 places on a grid over the 40 × 30 m plot
        // (not chosen: near the plot's centre lines the mid-angle axis can be the worse one
        // by up to ~2 cm, the review of inv32 found): over all, the mid-angle axis's RMS is
        // at least 25 % lower, and it is the nearer one in most cases.
        let (mut column_ss, mut angle_ss, mut nearer, mut cases) = (0.0, 0.0, 0, 0);
        for x in [4.0, 11.0, 18.0, 25.0, 32.0, 37.0] {
            for y in [4.0, 10.0, 17.0, 23.0, 27.0] {
                let at = (x, y);
                let mut items: Vec<Vec<Vector3<f64>>> = [0.0f64, 35.0, 70.0, 110.0, 150.0]
                    .iter()
                    .map(|yaw| cuboid_points(at, [2.6, 1.8, 2.4], yaw.to_radians()))
                    .collect();
                items.push(cylinder_points(at, 1.2, 2.4));
                items.push(cuboid_points(at, [0.6, 0.6, 2.2], 0.0));
                for points in &items {
                    let frames = corner_boxes(points, 1, |_, _, _| 0.0);
                    let truth = Vector2::new(at.0, at.1);
                    let column = (centre_ray_axis(&frames[0], at) - truth).norm();
                    let angle = (mid_angle_axis(&frames[0], at) - truth).norm();
                    column_ss += column * column;
                    angle_ss += angle * angle;
                    nearer += usize::from(angle < column);
                    cases += 1;
                }
            }
        }
        let rms = |ss: f64| (ss / cases as f64).sqrt() * 100.0;
        println!(
            "over {cases} cases: mid column RMS {:.2} cm, mid angle {:.2} cm, nearer in {nearer}",
            rms(column_ss),
            rms(angle_ss)
        );
        assert!(
            rms(angle_ss) < 0.75 * rms(column_ss),
            "{} vs {}",
            rms(angle_ss),
            rms(column_ss)
        );
        assert!(nearer * 10 >= cases * 8, "nearer in {nearer} of {cases}");
        // Calm's transformer as it stands: 6.5 cm → 4.5 cm.
        let frames = corner_boxes(
            &cuboid_points((31.0, 7.0), [2.6, 1.8, 2.4], 0.0),
            1,
            |_, _, _| 0.0,
        );
        let err = (mid_angle_axis(&frames[0], (31.0, 7.0)) - Vector2::new(31.0, 7.0)).norm();
        assert!((0.04..0.05).contains(&err), "{err}");
    }

    #[test]
    fn a_footprint_fit_finds_a_wide_item_where_box_centre_rays_miss_it() {
        // Calm's transformer: 2.6 × 1.8 × 2.4 m at (31, 7), its hot bushing a point 0.6 m off
        // its axis at 3.1 m (what the simulator's box holds too).
        let mut points = cuboid_points((31.0, 7.0), [2.6, 1.8, 2.4], 0.0);
        points.push(Vector3::new(31.6, 7.0, 3.1));
        let frames = corner_boxes(&points, 1, |_, _, _| 0.0);
        let axis = centre_ray_axis(&frames[0], (31.0, 7.0));
        let axis_err = (axis - Vector2::new(31.0, 7.0)).norm();
        // The box-centre rays' axis is centimetres off (the bias this fit removes).
        assert!(axis_err > 0.03, "centre rays {axis_err}");
        let mut cams = Vec::new();
        for _ in 0..MIN_EDGE_SAMPLES {
            add_boxes(&mut cams, &frames[0]);
        }
        let f = fit_footprint(&cams, 0.0, [axis.x, axis.y], 1.0, 2.6, None).expect("a fit");
        let err = (Vector2::new(f.centre_m[0], f.centre_m[1]) - Vector2::new(31.0, 7.0)).norm();
        assert!(err < 0.01, "fit {err} ({f:?})");
        assert!(f.rms < MAX_FIT_RMS, "{f:?}");
    }

    #[test]
    fn a_footprint_fit_holds_a_turned_item_under_box_noise() {
        // A disconnector 1.2 × 0.4 × 2.5 m turned 30°, boxes with 1.3 px of edge noise (σ
        // 0.0016 normalised) over 64 frames.
        let points = cuboid_points((14.0, 5.0), [1.2, 0.4, 2.5], 30f64.to_radians());
        let noise = |c: usize, e: usize, k: usize| {
            // A deterministic spread: ±1.3 px equivalent, zero mean over the frames.
            let x = ((c * 7 + e * 13 + k * 31) % 17) as f64 / 8.0 - 1.0;
            0.0016 * 1.3 * x
        };
        let frames = corner_boxes(&points, KEPT_EDGES, noise);
        let mut cams = Vec::new();
        for f in &frames {
            add_boxes(&mut cams, f);
        }
        let f = fit_footprint(&cams, 0.0, [14.1, 4.9], 0.4, 2.5, None).expect("a fit");
        let err = (Vector2::new(f.centre_m[0], f.centre_m[1]) - Vector2::new(14.0, 5.0)).norm();
        assert!(err < 0.02, "fit {err} ({f:?})");
        // Too few cameras with sides seen: no fit (yaw and size would trade with position).
        let two: Vec<CameraEdges> = cams.iter().take(2).cloned().collect();
        assert!(fit_footprint(&two, 0.0, [14.1, 4.9], 0.4, 2.5, None).is_none());
    }

    #[test]
    fn an_edge_a_static_neighbour_covers_is_left_out_and_one_it_does_not_is_kept() {
        // A breaker-sized cuboid; camera 1 sees a nearer neighbour over its right edge in
        // 80 % of the frames (the rest: the neighbour was missed) and the edge is cut 3 cm
        // inward at 15 m in every frame.
        let points = cuboid_points((14.0, 10.0), [0.6, 0.6, 2.2], 0.0);
        let mut frames = corner_boxes(&points, 40, |_, _, _| 0.0);
        let cams: Vec<CameraEdges> = {
            let mut c = Vec::new();
            for f in &frames {
                add_boxes(&mut c, f);
            }
            c
        };
        let truth = fit_footprint(&cams, 0.0, [14.05, 10.0], 0.3, 2.2, None).expect("a fit");
        for (k, f) in frames.iter_mut().enumerate() {
            f[0].edges[1] -= 0.002;
            if k % 5 != 0 {
                f[0].cover[1] = Some([f64::NEG_INFINITY, f64::INFINITY]);
            }
        }
        let mut cut = Vec::new();
        for f in &frames {
            add_boxes(&mut cut, f);
        }
        let p = [
            truth.centre_m[0],
            truth.centre_m[1],
            truth.yaw_rad,
            0.6,
            0.6,
            2.2,
        ];
        let used = |cams: &[CameraEdges]| {
            fit_targets(cams, Some((&p, 0.0)))
                .iter()
                .any(|&(i, k, _)| i == 0 && k == 1)
        };
        assert!(!used(&cut), "a covered edge's clear frames are cut too");
        let f = fit_footprint(&cut, 0.0, [14.05, 10.0], 0.3, 2.2, None).expect("a fit");
        let err = (Vector2::new(f.centre_m[0], f.centre_m[1]) - Vector2::new(14.0, 10.0)).norm();
        assert!(err < 0.01, "fit {err} ({f:?})");
        // A nearer box over the edge's column but far below its extreme corner (a parked
        // truck's low bonnet) hides nothing: the edge stays.
        let mut below = cams.clone();
        for (v, c) in &mut below[0].samples[1] {
            let _ = v;
            *c = Some([5.0, 6.0]);
        }
        assert!(used(&below));
    }

    #[test]
    fn a_class_size_prior_comes_from_three_other_fits() {
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        for (k, x) in [10.0, 12.0, 14.0, 16.0].iter().enumerate() {
            for t in 0..6 {
                inv.add_fix(&fix(t, "breaker", *x, 10.0, 0.03));
            }
            if k < 3 {
                inv.entries[k].footprint = Some(Footprint {
                    centre_m: [*x, 10.0],
                    yaw_rad: 0.0,
                    // Either order of the sides: the prior is long and short.
                    size_m: if k == 1 {
                        [0.5, 0.7]
                    } else {
                        [0.7, 0.5 + 0.02 * k as f64]
                    },
                    height_m: 2.2,
                    rms: 0.3,
                    cameras: 4,
                    covered_sides: 0,
                });
            }
        }
        assert_eq!(inv.class_size_m(3), Some([0.7, 0.5]));
        // Item 0's prior has two other fits only.
        assert_eq!(inv.class_size_m(0), None);
    }

    #[test]
    fn an_item_is_reported_at_its_footprint_fit() {
        // Fixes on the biased axis 5 cm off, with the boxes of the true cuboid: the item is
        // reported at the fit, not at the fixes' mean.
        let points = cuboid_points((31.0, 7.0), [2.6, 1.8, 2.4], 0.0);
        let frames = corner_boxes(&points, 40, |_, _, _| 0.0);
        let mut inv = Inventory::new([47.0, 8.0, 0.0], [-1.0, 30.0], 2.0);
        inv.footprint_fit = true;
        for (k, b) in frames.iter().enumerate() {
            let mut f = fix(k as u64, "transformer", 31.05, 7.0, 0.05);
            f.radius_m = Some(1.0);
            f.height_m = Some(2.4);
            f.boxes = b.clone();
            inv.add_fix(&f);
        }
        let items = inv.items();
        assert_eq!(items.len(), 1);
        let p = items[0].position_m;
        assert!(
            (p[0] - 31.0).abs() < 0.01 && (p[1] - 7.0).abs() < 0.01,
            "{p:?}"
        );
    }
}
