//! S0 §2 Eq. 26–32 as pure functions, in tCO2e, and the five-way split they produce.
//!
//! Inputs are in base units (kg, km, s, worker-seconds) and factors in tCO2e per base unit,
//! as [`crate::catalogue::Factor::t_per_base`] and [`crate::config::Resolved`] give them.

use serde::Serialize;

/// Eq. 27 term: C_jc,i = q_i × e_i.
pub fn material_t(quantity_base: f64, t_per_base: f64) -> f64 {
    quantity_base * t_per_base
}

/// Eq. 28 term: C_ys,i = M_i × D_i × e_i, with M in kg, D in km and e in tCO2e per kg·km.
pub fn transport_t(mass_kg: f64, distance_km: f64, t_per_kg_km: f64) -> f64 {
    mass_kg * distance_km * t_per_kg_km
}

/// Eq. 29: C_x = X × e, with X in worker-seconds and e in tCO2e per worker-second.
pub fn labour_t(worker_s: f64, t_per_worker_s: f64) -> f64 {
    worker_s * t_per_worker_s
}

/// Eq. 30: C_m = FC × e × OT, with FC in L/h, e in tCO2e per litre of fuel and OT in hours.
pub fn machinery_t(fuel_rate_l_per_h: f64, fuel_t_per_l: f64, operating_h: f64) -> f64 {
    fuel_rate_l_per_h * fuel_t_per_l * operating_h
}

/// Eq. 31 term: C_jn,i = (e_i × |U_j,i|) × Q_j,i — factor, usage count and quantity used per use.
/// Activity records report the consumed quantity directly, i.e. |U| = 1 and Q = quantity.
pub fn energy_t(t_per_base: f64, usage_count: f64, quantity_base: f64) -> f64 {
    t_per_base * usage_count.abs() * quantity_base
}

/// Eq. 32 term: CO2_m = CO2_d × X_m / X_d (design emission weighted by progress). A parallel
/// estimate: never part of [`Breakdown`] (see [`crate::design`]).
pub fn progress_t(design_t: f64, progress_base: f64, design_base: f64) -> f64 {
    design_t * progress_base / design_base
}

/// The five parts of Eq. 26 and their total, tCO2e. Only Eq. 27–31 terms go in; Eq. 32 (the
/// progress-based estimate) is reported apart and never added.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Breakdown {
    /// C_jc (Eq. 27).
    pub materials_t: f64,
    /// C_ys (Eq. 28): M × D × e per transport row, e per mode.
    pub transport_t: f64,
    /// C_x (Eq. 29).
    pub labour_t: f64,
    /// C_m (Eq. 30).
    pub machinery_t: f64,
    /// C_jn (Eq. 31).
    pub energy_t: f64,
    /// C_js (Eq. 26).
    pub total_t: f64,
}

/// Which part of Eq. 26 an emission belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Category {
    /// C_jc (Eq. 27).
    Materials,
    /// C_ys.
    Transport,
    /// C_x.
    Labour,
    /// C_m.
    Machinery,
    /// C_jn.
    Energy,
}

impl Category {
    /// All five, in report order.
    pub const ALL: [Category; 5] = [
        Category::Materials,
        Category::Transport,
        Category::Labour,
        Category::Machinery,
        Category::Energy,
    ];

    /// Lower-case name (`materials`, …).
    pub fn name(self) -> &'static str {
        match self {
            Category::Materials => "materials",
            Category::Transport => "transport",
            Category::Labour => "labour",
            Category::Machinery => "machinery",
            Category::Energy => "energy",
        }
    }

    /// Parses a lower-case name.
    pub fn from_name(name: &str) -> Option<Category> {
        Category::ALL.into_iter().find(|c| c.name() == name)
    }

    /// EN 15978 life-cycle module: A1–A3 product stage, A4 transport, A5 construction.
    pub fn en15978_module(self) -> &'static str {
        match self {
            Category::Materials => "A1-A3",
            Category::Transport => "A4",
            Category::Labour | Category::Machinery | Category::Energy => "A5",
        }
    }
}

impl Breakdown {
    /// Adds `t` to one part and to the total.
    pub fn add(&mut self, category: Category, t: f64) {
        match category {
            Category::Materials => self.materials_t += t,
            Category::Transport => self.transport_t += t,
            Category::Labour => self.labour_t += t,
            Category::Machinery => self.machinery_t += t,
            Category::Energy => self.energy_t += t,
        }
        self.total_t += t;
    }

    /// Eq. 26: C_js = (C_jc + C_ys + C_jn) + C_x + C_m, recomputed from the parts.
    pub fn eq26_total_t(&self) -> f64 {
        (self.materials_t + self.transport_t + self.energy_t) + self.labour_t + self.machinery_t
    }

    /// One part by category.
    pub fn get(&self, category: Category) -> f64 {
        match category {
            Category::Materials => self.materials_t,
            Category::Transport => self.transport_t,
            Category::Labour => self.labour_t,
            Category::Machinery => self.machinery_t,
            Category::Energy => self.energy_t,
        }
    }

    /// Sum of two breakdowns.
    pub fn plus(&self, other: &Breakdown) -> Breakdown {
        Breakdown {
            materials_t: self.materials_t + other.materials_t,
            transport_t: self.transport_t + other.transport_t,
            labour_t: self.labour_t + other.labour_t,
            machinery_t: self.machinery_t + other.machinery_t,
            energy_t: self.energy_t + other.energy_t,
            total_t: self.total_t + other.total_t,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::catalogue::Catalogue;
    use crate::config::Co2Config;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn eq27_ten_tonnes_of_steel_beam_is_23_80_t() {
        let cat = Catalogue::s0_table1().unwrap();
        let beam = cat.find("Hot rolled carbon steel beam").unwrap();
        assert!(close(material_t(10_000.0, beam.t_per_base), 23.80));
        // 50 m³ of C30: 50 × 175 kg = 8.75 t.
        let c30 = cat.find("concrete c30").unwrap();
        assert!(close(material_t(50.0, c30.t_per_base), 8.75));
    }

    #[test]
    fn eq28_mass_distance_factor() {
        // 20 t over 35 km at 0.1 kgCO2e/t·km = 70 kg.
        let t_per_kg_km = 0.1e-3 / 1000.0;
        assert!(close(transport_t(20_000.0, 35.0, t_per_kg_km), 0.070));
    }

    #[test]
    fn eq29_hundred_worker_days_is_0_095_t() {
        let r = Co2Config::default().resolve().unwrap();
        let worker_s = 100.0 * 8.0 * 3600.0;
        assert!(close(labour_t(worker_s, r.labour_t_per_worker_s), 0.095));
    }

    #[test]
    fn eq30_fuel_rate_times_factor_times_hours() {
        // 18 L/h for 10 h of diesel at 0.835 kg/L × 3.15 t/t: 180 L → 0.473445 t.
        let fuel_t_per_l = 0.835e-3 * 3.15;
        assert!(close(machinery_t(18.0, fuel_t_per_l, 10.0), 0.473_445));
    }

    #[test]
    fn eq31_diesel_and_electricity() {
        let cat = Catalogue::s0_table1().unwrap();
        let e = cat.find("Electricity").unwrap();
        assert!(close(energy_t(e.t_per_base, 1.0, 10.0), 5.81));
        let d = cat.find("Diesel").unwrap();
        // 1000 L at 0.835 kg/L = 835 kg.
        assert!((energy_t(d.t_per_base, 1.0, 835.0) - 2.630).abs() < 5e-4);
        // Five uses of 2 MWh each.
        assert!(close(energy_t(e.t_per_base, 5.0, 2.0), 5.81));
    }

    #[test]
    fn eq32_progress_weighted_design() {
        // 40 t design over 200 m³; 50 m³ placed → 10 t.
        assert!(close(progress_t(40.0, 50.0, 200.0), 10.0));
    }

    #[test]
    fn eq26_sums_the_five_parts() {
        let mut b = Breakdown::default();
        b.add(Category::Materials, 23.8);
        b.add(Category::Transport, 0.79);
        b.add(Category::Labour, 0.095);
        b.add(Category::Machinery, 0.473445);
        b.add(Category::Energy, 5.81);
        assert!(close(b.total_t, 30.968445));
        assert!(close(b.eq26_total_t(), b.total_t));
        assert_eq!(Category::Machinery.en15978_module(), "A5");
    }
}
