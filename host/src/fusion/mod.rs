//! Localisation: per-detection rays, cross-camera association and 3D fixes (N-view
//! triangulation, ground-plane fix from one view).

pub mod associate;
pub mod geom;

pub use associate::{associate, Cluster, Fix, Observation};
pub use geom::{ray_ray, triangulate, Ray, Triangulated, ViewGeom};
