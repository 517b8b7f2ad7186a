//! Inventory scoring: the host's inventory against the scenario's static equipment.
//!
//! Per class, items and true objects are matched one to one (Hungarian on horizontal
//! distance, gated at [`MATCH_GATE_M`]). Every object also names its nearest item of the class
//! within [`MERGE_REACH_M`]; an item named by two or more objects stands for several objects.
//! A true object left unmatched is *merged* when its nearest item stands for several objects,
//! else *missed*. An unmatched item that stands for several objects is counted through them; any
//! other unmatched item is a *split* when its nearest object is kept by another item (a second
//! item for one object), else *extra*. Position error is horizontal (footprint centre), height error is against the top of
//! the object above the ground, both over kept (matched) objects.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// An item closer than this to a true object of its class can be its match, metres. Half the
/// tightest spacing a substation row has (1.5 m): a merged pair's item, placed between two
/// neighbours, is 0.75 m from either and never matches.
pub const MATCH_GATE_M: f64 = 0.5;
/// How far an item may be from an object it merged or split, metres.
pub const MERGE_REACH_M: f64 = 2.0;

/// A true static object.
#[derive(Debug, Clone)]
pub struct TruthObject {
    pub class: String,
    /// Footprint centre, site frame, metres.
    pub position_m: [f64; 2],
    /// Top above the ground, metres.
    pub height_m: f64,
}

/// An inventory item as the host reports it.
#[derive(Debug, Clone)]
pub struct HostItem {
    pub id: u64,
    pub class: String,
    pub position_m: [f64; 2],
    pub height_m: Option<f64>,
}

/// Inventory figures of one class (or of all classes summed).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct InventoryCounts {
    /// True static objects.
    pub objects: usize,
    /// Host inventory items.
    pub items: usize,
    /// Objects matched one to one to an item within the gate.
    pub kept: usize,
    /// Objects not kept because an item of another object stands for them.
    pub merged: usize,
    /// Objects with no item near them.
    pub missed: usize,
    /// Items that are a second item of a kept object.
    pub split: usize,
    /// Items with no object of their class near them.
    pub extra: usize,
}

/// The inventory part of the report.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct InventoryScore {
    /// All classes summed.
    #[serde(flatten)]
    pub total: InventoryCounts,
    /// kept ÷ objects.
    pub kept_ratio: Option<f64>,
    /// extra ÷ objects.
    pub extra_ratio: Option<f64>,
    /// Horizontal RMSE of kept objects' items, metres.
    pub position_rmse_m: Option<f64>,
    /// Height RMSE of kept objects whose item has a height, metres.
    pub height_rmse_m: Option<f64>,
    /// Kept objects whose item reports no height.
    pub kept_without_height: usize,
    /// Worst height error over kept objects, metres (signed: + the item is taller).
    pub height_worst_m: Option<f64>,
    /// The counts per class.
    pub by_class: BTreeMap<String, InventoryCounts>,
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Scores `items` against `truth` (see the module doc).
pub fn score_inventory(truth: &[TruthObject], items: &[HostItem]) -> InventoryScore {
    let mut classes: Vec<&str> = truth
        .iter()
        .map(|t| t.class.as_str())
        .chain(items.iter().map(|i| i.class.as_str()))
        .collect();
    classes.sort_unstable();
    classes.dedup();
    let mut score = InventoryScore::default();
    let (mut pos_sq, mut pos_n, mut h_sq, mut h_n) = (0.0, 0usize, 0.0, 0usize);
    for class in classes {
        let objs: Vec<&TruthObject> = truth.iter().filter(|t| t.class == class).collect();
        let its: Vec<&HostItem> = items.iter().filter(|i| i.class == class).collect();
        let costs: Vec<f64> = objs
            .iter()
            .flat_map(|o| its.iter().map(|i| dist(o.position_m, i.position_m)))
            // Pairs beyond the gate are forbidden, not merely expensive: a forced full
            // assignment would trade a good pair for two gated-out ones.
            .map(|d| if d <= MATCH_GATE_M { d } else { f64::INFINITY })
            .collect();
        let assigned = host::hungarian::assign(&costs, objs.len(), its.len(), MATCH_GATE_M);
        let mut item_of_obj = vec![None; objs.len()];
        let mut obj_of_item = vec![None; its.len()];
        for (o, a) in assigned.iter().enumerate() {
            if let Some(i) = *a {
                item_of_obj[o] = Some(i);
                obj_of_item[i] = Some(o);
            }
        }
        let nearest = |p: [f64; 2], n: usize, at: &dyn Fn(usize) -> [f64; 2]| {
            (0..n)
                .map(|k| (dist(p, at(k)), k))
                .filter(|(d, _)| *d <= MERGE_REACH_M)
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .map(|(_, k)| k)
        };
        let nearest_item: Vec<Option<usize>> = objs
            .iter()
            .map(|o| nearest(o.position_m, its.len(), &|k| its[k].position_m))
            .collect();
        let mut claims = vec![0usize; its.len()];
        for i in nearest_item.iter().flatten() {
            claims[*i] += 1;
        }
        let mut c = InventoryCounts {
            objects: objs.len(),
            items: its.len(),
            ..InventoryCounts::default()
        };
        for (o, obj) in objs.iter().enumerate() {
            match item_of_obj[o] {
                Some(i) => {
                    c.kept += 1;
                    let item = its[i];
                    pos_sq += dist(obj.position_m, item.position_m).powi(2);
                    pos_n += 1;
                    match item.height_m {
                        Some(h) => {
                            let e = h - obj.height_m;
                            h_sq += e * e;
                            h_n += 1;
                            if score.height_worst_m.is_none_or(|w: f64| e.abs() > w.abs()) {
                                score.height_worst_m = Some(e);
                            }
                        }
                        None => score.kept_without_height += 1,
                    }
                }
                None if nearest_item[o].is_some_and(|i| claims[i] >= 2) => c.merged += 1,
                None => c.missed += 1,
            }
        }
        for (i, item) in its.iter().enumerate() {
            if obj_of_item[i].is_some() || claims[i] >= 2 {
                continue;
            }
            let near = nearest(item.position_m, objs.len(), &|k| objs[k].position_m);
            if near.is_some_and(|o| item_of_obj[o].is_some()) {
                c.split += 1;
            } else {
                c.extra += 1;
            }
        }
        let t = &mut score.total;
        t.objects += c.objects;
        t.items += c.items;
        t.kept += c.kept;
        t.merged += c.merged;
        t.missed += c.missed;
        t.split += c.split;
        t.extra += c.extra;
        score.by_class.insert(class.to_string(), c);
    }
    if score.total.objects > 0 {
        let n = score.total.objects as f64;
        score.kept_ratio = Some(score.total.kept as f64 / n);
        score.extra_ratio = Some(score.total.extra as f64 / n);
    }
    score.position_rmse_m = (pos_n > 0).then(|| (pos_sq / pos_n as f64).sqrt());
    score.height_rmse_m = (h_n > 0).then(|| (h_sq / h_n as f64).sqrt());
    score
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obj(x: f64) -> TruthObject {
        TruthObject {
            class: "breaker".into(),
            position_m: [x, 0.0],
            height_m: 2.2,
        }
    }
    fn item(id: u64, x: f64, h: f64) -> HostItem {
        HostItem {
            id,
            class: "breaker".into(),
            position_m: [x, 0.0],
            height_m: Some(h),
        }
    }

    #[test]
    fn a_row_of_five_merged_into_three_counts_two_merges() {
        // The case: five breakers 1.5 m apart; two merged pairs placed between them.
        let truth: Vec<_> = (0..5).map(|k| obj(1.5 * k as f64)).collect();
        let items = vec![item(1, 0.75, 2.3), item(2, 3.0, 2.3), item(3, 5.25, 2.3)];
        let s = score_inventory(&truth, &items);
        assert_eq!(s.total.kept, 1, "{s:?}");
        assert_eq!(s.total.merged, 4);
        assert_eq!(s.total.missed + s.total.extra + s.total.split, 0);
        assert!((s.height_rmse_m.unwrap() - 0.1).abs() < 1e-9);
    }

    #[test]
    fn one_item_for_two_neighbours_is_a_merge_and_a_second_item_is_a_split() {
        let truth = vec![obj(0.0), obj(1.5), obj(10.0)];
        // Item 1 sits on object 0 (kept) and stands for object 1 too; object 2 has two items.
        let items = vec![item(1, 0.1, 2.2), item(2, 10.0, 2.25), item(3, 10.8, 2.2)];
        let s = score_inventory(&truth, &items);
        assert_eq!(s.total.kept, 2);
        assert_eq!(s.total.merged, 1);
        assert_eq!(s.total.split, 1);
        assert_eq!(s.total.extra, 0);
        assert!((s.position_rmse_m.unwrap() - (0.01f64 / 2.0).sqrt()).abs() < 1e-9);
        assert!((s.height_worst_m.unwrap() - 0.05).abs() < 1e-9);
    }

    #[test]
    fn classes_never_match_each_other() {
        let truth = vec![obj(0.0)];
        let mut other = item(1, 0.0, 2.2);
        other.class = "cabinet".into();
        let s = score_inventory(&truth, &[other]);
        assert_eq!(s.total.kept, 0);
        assert_eq!(s.total.missed, 1);
        assert_eq!(s.total.extra, 1);
        assert_eq!(s.kept_ratio, Some(0.0));
    }
}
