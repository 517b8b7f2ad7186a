//! IFC interpretation on top of [`crate::step`]: units (`IfcUnitAssignment`, SI prefixes,
//! conversion-based units), placements (`IfcLocalPlacement` chains), body geometry
//! (extrusions of rectangle/circle/polyline profiles, faceted breps, triangulated and
//! polygonal face sets, mapped items, half-space clipping), quantities, materials,
//! storeys, groups and `IfcMapConversion`. Output is in the model's world frame, metres.

use std::collections::HashMap;

use crate::mesh::{self, cross, dot, normalize, Affine, Mesh, V3};
use crate::step::{Entity, StepFile, Value};
use crate::{Quantity, QuantityKind};

/// Something in the IFC content could not be interpreted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IfcError {
    /// A required entity or attribute is missing or has the wrong kind.
    #[error("#{id} {type_name}: {message}")]
    Bad {
        /// Instance id.
        id: u64,
        /// Its type.
        type_name: String,
        /// What was wrong.
        message: String,
    },
    /// A reference points to no instance.
    #[error("reference #{0} points to no instance")]
    Dangling(u64),
    /// A unit could not be converted to SI.
    #[error("unit #{id}: {message}")]
    Unit {
        /// Instance id.
        id: u64,
        /// What was wrong.
        message: String,
    },
    /// A geometry kind this reader does not evaluate.
    #[error("#{id} {type_name}: geometry not supported")]
    Unsupported {
        /// Instance id.
        id: u64,
        /// Its type.
        type_name: String,
    },
}

type R<T> = Result<T, IfcError>;

/// SI factors of the project units (one project unit = factor SI units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Units {
    /// Metres per length unit.
    pub length: f64,
    /// Square metres per area unit.
    pub area: f64,
    /// Cubic metres per volume unit.
    pub volume: f64,
    /// Kilograms per mass unit.
    pub mass: f64,
    /// Seconds per time unit.
    pub time: f64,
}

impl Default for Units {
    fn default() -> Self {
        Units {
            length: 1.0,
            area: 1.0,
            volume: 1.0,
            mass: 1.0,
            time: 1.0,
        }
    }
}

/// `IfcMapConversion` read from the file (values as written, in map units).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MapConversion {
    /// Eastings of the model origin.
    pub eastings: f64,
    /// Northings of the model origin.
    pub northings: f64,
    /// Orthogonal height of the model origin.
    pub orthogonal_height: f64,
    /// Model x axis in the map, abscissa.
    pub x_axis_abscissa: f64,
    /// Model x axis in the map, ordinate.
    pub x_axis_ordinate: f64,
    /// Scale (1 when not given).
    pub scale: f64,
    /// Whether the file states Scale. Without it, model metres map to CRS metres whatever
    /// the two units are (the common reading of files that omit it), instead of 1:1 units.
    pub scale_given: bool,
    /// Metres per map unit (`IfcProjectedCRS.MapUnit`, else the project length unit).
    pub map_unit_m: f64,
}

impl MapConversion {
    /// Map from model world coordinates in metres to the projected CRS, metres.
    pub fn to_crs(&self, project_length_m: f64) -> Affine {
        let yaw = self.x_axis_ordinate.atan2(self.x_axis_abscissa);
        // p_map_units = Scale * R * p_project_units + E ; p_m = map_unit * p_map_units,
        // with p_project_units = p_m / project_length.
        let k = if self.scale_given {
            self.map_unit_m * self.scale / project_length_m
        } else {
            1.0
        };
        let rot = Affine::yaw_then_translate(yaw, [0.0; 3]);
        let lin = rot.then_after(&Affine::scaling(k));
        Affine {
            t: mesh::scale(
                [self.eastings, self.northings, self.orthogonal_height],
                self.map_unit_m,
            ),
            ..lin
        }
    }
}

/// One element as read from the IFC, before the site transform.
#[derive(Debug, Clone)]
pub struct RawElement {
    /// Instance id.
    pub id: u64,
    /// GlobalId.
    pub global_id: String,
    /// IFC class in schema spelling.
    pub ifc_type: String,
    /// Name (empty when not given).
    pub name: String,
    /// Body geometry in the model world frame, metres.
    pub mesh: Mesh,
    /// Sum of the absolute volumes of its closed solids, m3 (`None` without geometry).
    pub mesh_volume_m3: Option<f64>,
    /// Why geometry is missing or partial.
    pub geometry_note: Option<String>,
    /// Quantities in SI.
    pub quantities: Vec<Quantity>,
    /// Material names.
    pub materials: Vec<String>,
    /// Containing storey / spatial structure name.
    pub storey: Option<String>,
    /// Group name.
    pub group: Option<String>,
    /// GlobalId of the element this one is a part of (IfcRelAggregates / IfcRelNests).
    pub whole: Option<String>,
    /// Elements that are parts of this one (an assembly is booked by its parts).
    pub parts: usize,
}

/// The whole IFC content this crate uses.
#[derive(Debug, Clone)]
pub struct IfcContent {
    /// `FILE_SCHEMA`.
    pub schema: String,
    /// Project units.
    pub units: Units,
    /// Geo-referencing, when present.
    pub map_conversion: Option<MapConversion>,
    /// Elements, in instance order.
    pub elements: Vec<RawElement>,
}

struct Reader<'a> {
    f: &'a StepFile,
    units: Units,
    placements: HashMap<u64, Affine>,
}

/// IFC's FirstProjAxis: the x axis from `z` and a reference direction, projected onto the
/// plane normal to `z`; when the reference was not stated and is parallel to `z` (an axis
/// along x), the rule's fallback (0, 0, 1) is used.
fn first_proj_axis(z: V3, x_ref: V3, defaulted: bool) -> Option<V3> {
    let project = |v: V3| normalize(mesh::sub(v, mesh::scale(z, dot(v, z))));
    project(x_ref).or_else(|| {
        if defaulted {
            project([0.0, 0.0, 1.0])
        } else {
            None
        }
    })
}

fn bad(id: u64, e: &Entity, message: impl Into<String>) -> IfcError {
    IfcError::Bad {
        id,
        type_name: e.type_name.clone(),
        message: message.into(),
    }
}

impl<'a> Reader<'a> {
    fn get(&self, id: u64) -> R<&'a Entity> {
        self.f.get(id).ok_or(IfcError::Dangling(id))
    }

    fn get_ref(&self, v: &Value) -> Option<(u64, &'a Entity)> {
        let id = v.as_ref_id()?;
        self.f.get(id).map(|e| (id, e))
    }

    fn ref_arg(&self, id: u64, e: &Entity, i: usize, what: &str) -> R<(u64, &'a Entity)> {
        let r = e
            .arg(i)
            .as_ref_id()
            .ok_or_else(|| bad(id, e, format!("{what} (attribute {i}) missing")))?;
        Ok((r, self.get(r)?))
    }

    fn num_arg(&self, id: u64, e: &Entity, i: usize, what: &str) -> R<f64> {
        e.arg(i)
            .as_f64()
            .filter(|v| v.is_finite())
            .ok_or_else(|| bad(id, e, format!("{what} (attribute {i}) is not a number")))
    }

    fn point(&self, id: u64) -> R<V3> {
        let e = self.get(id)?;
        let c: Vec<f64> = e
            .arg(0)
            .as_list()
            .iter()
            .filter_map(Value::as_f64)
            .collect();
        if !c.iter().all(|v| v.is_finite()) || c.is_empty() || c.len() > 3 {
            return Err(bad(id, e, "expected 1 to 3 coordinates"));
        }
        Ok([c[0], *c.get(1).unwrap_or(&0.0), *c.get(2).unwrap_or(&0.0)])
    }

    fn direction(&self, v: &Value, default: V3) -> R<V3> {
        let Some(id) = v.as_ref_id() else {
            return Ok(default);
        };
        let e = self.get(id)?;
        let c: Vec<f64> = e
            .arg(0)
            .as_list()
            .iter()
            .filter_map(Value::as_f64)
            .collect();
        let d = [
            *c.first().unwrap_or(&0.0),
            *c.get(1).unwrap_or(&0.0),
            *c.get(2).unwrap_or(&0.0),
        ];
        normalize(d).ok_or_else(|| bad(id, e, "zero or invalid direction"))
    }

    /// An axis placement (2D or 3D) as an affine map, lengths in project units.
    fn axis_placement(&self, v: &Value) -> R<Affine> {
        let Some((id, e)) = self.get_ref(v) else {
            return Ok(Affine::IDENTITY);
        };
        let origin = match e.arg(0).as_ref_id() {
            Some(p) => self.point(p)?,
            None => [0.0; 3],
        };
        let (z, x_ref) = match e.type_name.as_str() {
            "IFCAXIS2PLACEMENT3D" => (
                self.direction(e.arg(1), [0.0, 0.0, 1.0])?,
                self.direction(e.arg(2), [1.0, 0.0, 0.0])?,
            ),
            "IFCAXIS2PLACEMENT2D" => ([0.0, 0.0, 1.0], self.direction(e.arg(1), [1.0, 0.0, 0.0])?),
            _ => return Err(bad(id, e, "expected IfcAxis2Placement3D/2D")),
        };
        let x = first_proj_axis(z, x_ref, e.arg(2).as_ref_id().is_none())
            .ok_or_else(|| bad(id, e, "RefDirection parallel to Axis"))?;
        let y = cross(z, x);
        Ok(Affine::from_axes(x, y, z, origin))
    }

    /// World placement of an `IfcLocalPlacement` (project units), following PlacementRelTo.
    fn placement(&mut self, id: u64, depth: usize) -> R<Affine> {
        if let Some(a) = self.placements.get(&id) {
            return Ok(*a);
        }
        let e = self.get(id)?;
        if depth > 256 {
            return Err(bad(id, e, "placement chain too deep (cycle?)"));
        }
        if e.type_name != "IFCLOCALPLACEMENT" {
            return Err(IfcError::Unsupported {
                id,
                type_name: e.type_name.clone(),
            });
        }
        let local = self.axis_placement(e.arg(1))?;
        let world = match e.arg(0).as_ref_id() {
            Some(parent) => self.placement(parent, depth + 1)?.then_after(&local),
            None => local,
        };
        self.placements.insert(id, world);
        Ok(world)
    }

    fn transformation_operator(&self, v: &Value) -> R<Affine> {
        let Some((id, e)) = self.get_ref(v) else {
            return Ok(Affine::IDENTITY);
        };
        // IfcCartesianTransformationOperator3D(Axis1, Axis2, LocalOrigin, Scale, Axis3[, Scale2, Scale3]).
        let origin = match e.arg(2).as_ref_id() {
            Some(p) => self.point(p)?,
            None => [0.0; 3],
        };
        let s = e.arg(3).as_f64().unwrap_or(1.0);
        let is_3d = e
            .type_name
            .starts_with("IFCCARTESIANTRANSFORMATIONOPERATOR3D");
        let z = if is_3d {
            self.direction(e.arg(4), [0.0, 0.0, 1.0])?
        } else {
            [0.0, 0.0, 1.0]
        };
        let x_ref = self.direction(e.arg(0), [1.0, 0.0, 0.0])?;
        let x = first_proj_axis(z, x_ref, e.arg(0).as_ref_id().is_none())
            .ok_or_else(|| bad(id, e, "Axis1 parallel to Axis3"))?;
        // SecondProjAxis: a stated Axis2 keeps its sign (a mirrored instance); else z × x.
        let y = match e.arg(1).as_ref_id() {
            Some(_) => {
                let v = self.direction(e.arg(1), [0.0, 1.0, 0.0])?;
                let v = mesh::sub(v, mesh::scale(z, dot(v, z)));
                normalize(mesh::sub(v, mesh::scale(x, dot(v, x))))
                    .ok_or_else(|| bad(id, e, "Axis2 parallel to Axis1 or Axis3"))?
            }
            None => cross(z, x),
        };
        let (s2, s3) = if e.type_name.ends_with("NONUNIFORM") {
            (
                e.arg(if is_3d { 5 } else { 4 }).as_f64().unwrap_or(s),
                e.arg(6).as_f64().unwrap_or(s),
            )
        } else {
            (s, s)
        };
        Ok(Affine::from_axes(
            mesh::scale(x, s),
            mesh::scale(y, s2),
            mesh::scale(z, s3),
            origin,
        ))
    }

    /// The closed 2D outline of a profile in its own position (project units).
    fn profile(&self, id: u64) -> R<Vec<[f64; 2]>> {
        let e = self.get(id)?;
        let pos = |i: usize| self.axis_placement(e.arg(i));
        let place = |a: Affine, pts: Vec<[f64; 2]>| -> Vec<[f64; 2]> {
            pts.into_iter()
                .map(|p| {
                    let q = a.apply([p[0], p[1], 0.0]);
                    [q[0], q[1]]
                })
                .collect()
        };
        match e.type_name.as_str() {
            "IFCRECTANGLEPROFILEDEF" => {
                let (x, y) = (
                    self.num_arg(id, e, 3, "XDim")? / 2.0,
                    self.num_arg(id, e, 4, "YDim")? / 2.0,
                );
                Ok(place(pos(2)?, vec![[-x, -y], [x, -y], [x, y], [-x, y]]))
            }
            "IFCCIRCLEPROFILEDEF" => {
                let r = self.num_arg(id, e, 3, "Radius")?;
                // 64 chords: the area is (64/2π)·sin(2π/64) = 0.9984 of the circle's.
                let n = 64;
                let pts = (0..n)
                    .map(|k| {
                        let a = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
                        [r * a.cos(), r * a.sin()]
                    })
                    .collect();
                Ok(place(pos(2)?, pts))
            }
            "IFCARBITRARYCLOSEDPROFILEDEF" => {
                let (cid, _) = self.ref_arg(id, e, 2, "OuterCurve")?;
                self.curve_points(cid)
            }
            _ => Err(IfcError::Unsupported {
                id,
                type_name: e.type_name.clone(),
            }),
        }
    }

    fn curve_points(&self, id: u64) -> R<Vec<[f64; 2]>> {
        let e = self.get(id)?;
        let mut pts: Vec<[f64; 2]> = match e.type_name.as_str() {
            "IFCPOLYLINE" => e
                .arg(0)
                .as_list()
                .iter()
                .map(|v| {
                    let p = v
                        .as_ref_id()
                        .ok_or_else(|| bad(id, e, "point is not a reference"))?;
                    self.point(p).map(|q| [q[0], q[1]])
                })
                .collect::<R<_>>()?,
            "IFCINDEXEDPOLYCURVE" => {
                if !matches!(e.arg(1), Value::Null) {
                    for s in e.arg(1).as_list() {
                        if !matches!(s, Value::Typed(t, _) if t == "IFCLINEINDEX") {
                            return Err(IfcError::Unsupported {
                                id,
                                type_name: "IFCINDEXEDPOLYCURVE (arc segments)".into(),
                            });
                        }
                    }
                }
                let (lid, list) = self.ref_arg(id, e, 0, "Points")?;
                list.arg(0)
                    .as_list()
                    .iter()
                    .map(|p| {
                        let c: Vec<f64> = p.as_list().iter().filter_map(Value::as_f64).collect();
                        (c.len() >= 2)
                            .then(|| [c[0], c[1]])
                            .ok_or_else(|| bad(lid, list, "expected 2D coordinates"))
                    })
                    .collect::<R<_>>()?
            }
            _ => {
                return Err(IfcError::Unsupported {
                    id,
                    type_name: e.type_name.clone(),
                })
            }
        };
        if pts.len() > 1 && pts.first() == pts.last() {
            pts.pop();
        }
        if pts.len() < 3 {
            return Err(bad(id, e, "closed profile needs at least 3 points"));
        }
        Ok(pts)
    }

    fn poly_loop(&self, id: u64) -> R<Vec<V3>> {
        let e = self.get(id)?;
        if e.type_name != "IFCPOLYLOOP" {
            return Err(IfcError::Unsupported {
                id,
                type_name: e.type_name.clone(),
            });
        }
        e.arg(0)
            .as_list()
            .iter()
            .map(|v| {
                let p = v
                    .as_ref_id()
                    .ok_or_else(|| bad(id, e, "point is not a reference"))?;
                self.point(p)
            })
            .collect()
    }

    fn faceted_shell(&self, id: u64) -> R<Mesh> {
        let shell = self.get(id)?;
        let mut m = Mesh::default();
        for f in shell.arg(0).as_list() {
            let fid = f
                .as_ref_id()
                .ok_or_else(|| bad(id, shell, "face is not a reference"))?;
            let face = self.get(fid)?;
            let bounds = face.arg(0).as_list();
            if bounds.len() != 1 {
                // Faces with inner loops (holes) are not triangulated by this reader.
                return Err(IfcError::Unsupported {
                    id: fid,
                    type_name: "IFCFACE with inner bounds".into(),
                });
            }
            let bid = bounds[0]
                .as_ref_id()
                .ok_or_else(|| bad(fid, face, "bound is not a reference"))?;
            let bound = self.get(bid)?;
            let (lid, _) = self.ref_arg(bid, bound, 0, "Bound")?;
            let mut pts = self.poly_loop(lid)?;
            if bound.arg(1).as_enum() == Some("F") {
                pts.reverse();
            }
            let base = m.positions.len() as u32;
            for t in mesh::triangulate_3d(&pts) {
                m.triangles.push(t.map(|i| base + i as u32));
            }
            m.positions.extend(pts);
        }
        Ok(m)
    }

    fn coord_list(&self, id: u64) -> R<Vec<V3>> {
        let e = self.get(id)?;
        e.arg(0)
            .as_list()
            .iter()
            .map(|p| {
                let c: Vec<f64> = p.as_list().iter().filter_map(Value::as_f64).collect();
                (c.len() == 3 && c.iter().all(|v| v.is_finite()))
                    .then(|| [c[0], c[1], c[2]])
                    .ok_or_else(|| bad(id, e, "expected 3D coordinates"))
            })
            .collect()
    }

    fn index(&self, id: u64, e: &Entity, v: &Value, pn: &[usize], n: usize) -> R<u32> {
        let k = match v {
            Value::Int(k) if *k >= 1 => *k as usize - 1,
            _ => return Err(bad(id, e, "index is not a positive integer")),
        };
        let k = if pn.is_empty() {
            k
        } else {
            *pn.get(k)
                .ok_or_else(|| bad(id, e, "index beyond PnIndex"))?
        };
        if k >= n {
            return Err(bad(
                id,
                e,
                format!("index {} beyond the {n} coordinates", k + 1),
            ));
        }
        Ok(k as u32)
    }

    fn pn_index(&self, id: u64, e: &Entity, v: &Value) -> R<Vec<usize>> {
        v.as_list()
            .iter()
            .map(|x| match x {
                Value::Int(k) if *k >= 1 => Ok(*k as usize - 1),
                _ => Err(bad(id, e, "PnIndex is not a positive integer")),
            })
            .collect()
    }

    /// One representation item as a mesh in its own coordinates (project units).
    fn item(&mut self, id: u64, depth: usize) -> R<Vec<Mesh>> {
        let e = self.get(id)?;
        if depth > 32 {
            return Err(bad(id, e, "representation nesting too deep (cycle?)"));
        }
        match e.type_name.as_str() {
            "IFCEXTRUDEDAREASOLID" => {
                let (pid, _) = self.ref_arg(id, e, 0, "SweptArea")?;
                let profile = self.profile(pid)?;
                let pos = self.axis_placement(e.arg(1))?;
                let dir = self.direction(e.arg(2), [0.0, 0.0, 1.0])?;
                let depth = self.num_arg(id, e, 3, "Depth")?;
                let mut m = mesh::extrude(&profile, mesh::scale(dir, depth));
                m.transform(&pos);
                Ok(vec![m])
            }
            "IFCFACETEDBREP" => {
                let (sid, _) = self.ref_arg(id, e, 0, "Outer")?;
                Ok(vec![self.faceted_shell(sid)?])
            }
            "IFCTRIANGULATEDFACESET" => {
                let (cid, _) = self.ref_arg(id, e, 0, "Coordinates")?;
                let positions = self.coord_list(cid)?;
                let pn = self.pn_index(id, e, e.arg(4))?;
                let n = positions.len();
                let triangles = e
                    .arg(3)
                    .as_list()
                    .iter()
                    .map(|t| {
                        let ix = t.as_list();
                        if ix.len() != 3 {
                            return Err(bad(id, e, "CoordIndex entry is not a triangle"));
                        }
                        Ok([
                            self.index(id, e, &ix[0], &pn, n)?,
                            self.index(id, e, &ix[1], &pn, n)?,
                            self.index(id, e, &ix[2], &pn, n)?,
                        ])
                    })
                    .collect::<R<_>>()?;
                Ok(vec![Mesh {
                    positions,
                    triangles,
                }])
            }
            "IFCPOLYGONALFACESET" => {
                let (cid, _) = self.ref_arg(id, e, 0, "Coordinates")?;
                let coords = self.coord_list(cid)?;
                let pn = self.pn_index(id, e, e.arg(3))?;
                let mut m = Mesh::default();
                for f in e.arg(2).as_list() {
                    let fid = f
                        .as_ref_id()
                        .ok_or_else(|| bad(id, e, "face is not a reference"))?;
                    let face = self.get(fid)?;
                    if face.type_name != "IFCINDEXEDPOLYGONALFACE" {
                        return Err(IfcError::Unsupported {
                            id: fid,
                            type_name: face.type_name.clone(),
                        });
                    }
                    let pts: Vec<V3> = face
                        .arg(0)
                        .as_list()
                        .iter()
                        .map(|v| Ok(coords[self.index(fid, face, v, &pn, coords.len())? as usize]))
                        .collect::<R<_>>()?;
                    let base = m.positions.len() as u32;
                    for t in mesh::triangulate_3d(&pts) {
                        m.triangles.push(t.map(|i| base + i as u32));
                    }
                    m.positions.extend(pts);
                }
                Ok(vec![m])
            }
            "IFCMAPPEDITEM" => {
                let (sid, source) = self.ref_arg(id, e, 0, "MappingSource")?;
                // The mapped representation sits in MappingOrigin's frame, placed by the
                // target operator: p = Target * Origin * p_rep.
                let origin = self.axis_placement(source.arg(0))?;
                let target = self.transformation_operator(e.arg(1))?;
                let (rid, rep) = self.ref_arg(sid, source, 1, "MappedRepresentation")?;
                let _ = rid;
                let a = target.then_after(&origin);
                let mut out = Vec::new();
                for it in rep.arg(3).as_list() {
                    let iid = it
                        .as_ref_id()
                        .ok_or_else(|| bad(sid, source, "item is not a reference"))?;
                    for mut m in self.item(iid, depth + 1)? {
                        m.transform(&a);
                        out.push(m);
                    }
                }
                Ok(out)
            }
            "IFCBOOLEANCLIPPINGRESULT" | "IFCBOOLEANRESULT" => {
                if e.arg(0).as_enum() != Some("DIFFERENCE") {
                    return Err(IfcError::Unsupported {
                        id,
                        type_name: format!("{} {:?}", e.type_name, e.arg(0)),
                    });
                }
                let (fid, _) = self.ref_arg(id, e, 1, "FirstOperand")?;
                let (hid, half) = self.ref_arg(id, e, 2, "SecondOperand")?;
                if half.type_name != "IFCHALFSPACESOLID" {
                    return Err(IfcError::Unsupported {
                        id: hid,
                        type_name: half.type_name.clone(),
                    });
                }
                let (plid, plane) = self.ref_arg(hid, half, 0, "BaseSurface")?;
                if plane.type_name != "IFCPLANE" {
                    return Err(IfcError::Unsupported {
                        id: plid,
                        type_name: plane.type_name.clone(),
                    });
                }
                let frame = self.axis_placement(plane.arg(0))?;
                let point = frame.t;
                let normal = frame.apply_dir([0.0, 0.0, 1.0]);
                // AgreementFlag TRUE: the half space's material lies opposite the normal;
                // DIFFERENCE removes it, keeping the normal side (and the reverse for FALSE).
                let agree = half.arg(1).as_enum() != Some("F");
                let keep = if agree {
                    normal
                } else {
                    mesh::scale(normal, -1.0)
                };
                Ok(self
                    .item(fid, depth + 1)?
                    .into_iter()
                    .map(|m| m.clip_by_plane(point, keep))
                    .collect())
            }
            _ => Err(IfcError::Unsupported {
                id,
                type_name: e.type_name.clone(),
            }),
        }
    }

    /// The body of a product: chosen representation, each item as a closed mesh.
    fn body(&mut self, shape: &Value) -> R<Vec<Mesh>> {
        let Some((sid, shape)) = self.get_ref(shape) else {
            return Ok(Vec::new());
        };
        let reps: Vec<(u64, &Entity)> = shape
            .arg(2)
            .as_list()
            .iter()
            .filter_map(|v| self.get_ref(v))
            .filter(|(_, r)| r.type_name == "IFCSHAPEREPRESENTATION")
            .collect();
        let ident = |r: &Entity| r.arg(1).as_str().unwrap_or("").to_ascii_lowercase();
        let chosen = reps
            .iter()
            .find(|(_, r)| ident(r) == "body")
            .or_else(|| reps.iter().find(|(_, r)| ident(r) == "facetation"))
            .or_else(|| {
                reps.iter().find(|(_, r)| {
                    !matches!(
                        ident(r).as_str(),
                        "axis" | "footprint" | "box" | "annotation" | "profile"
                    )
                })
            });
        let Some((_, rep)) = chosen else {
            let _ = sid;
            return Ok(Vec::new());
        };
        let mut out = Vec::new();
        for it in rep.arg(3).as_list() {
            if let Some(iid) = it.as_ref_id() {
                out.extend(self.item(iid, 0)?);
            }
        }
        Ok(out)
    }

    fn si_unit_factor(&self, id: u64) -> R<(String, f64)> {
        self.unit_factor(id, 0)
    }

    fn unit_factor(&self, id: u64, depth: usize) -> R<(String, f64)> {
        let e = self.get(id)?;
        let unit_err = |m: String| IfcError::Unit { id, message: m };
        if depth > 8 {
            return Err(unit_err(
                "conversion-based units nested too deep (cycle?)".into(),
            ));
        }
        match e.type_name.as_str() {
            "IFCSIUNIT" => {
                let kind = e.arg(1).as_enum().unwrap_or("").to_string();
                let prefix = match e.arg(2).as_enum() {
                    None => 1.0,
                    Some(p) => prefix_factor(p)
                        .ok_or_else(|| unit_err(format!("unknown SI prefix .{p}.")))?,
                };
                let name = e.arg(3).as_enum().unwrap_or("");
                let f = match name {
                    "METRE" => prefix,
                    "SQUARE_METRE" => prefix * prefix,
                    "CUBIC_METRE" => prefix * prefix * prefix,
                    "GRAM" => prefix * 1e-3,
                    _ => prefix,
                };
                Ok((kind, f))
            }
            "IFCCONVERSIONBASEDUNIT" | "IFCCONVERSIONBASEDUNITWITHOFFSET" => {
                let kind = e.arg(1).as_enum().unwrap_or("").to_string();
                let name = e.arg(2).as_str().unwrap_or("").to_string();
                let from_factor = (|| -> R<Option<f64>> {
                    let Some((mid, m)) = self.get_ref(e.arg(3)) else {
                        return Ok(None);
                    };
                    let v = m
                        .arg(0)
                        .as_f64()
                        .ok_or_else(|| bad(mid, m, "ValueComponent is not a number"))?;
                    let Some(uid) = m.arg(1).as_ref_id() else {
                        return Ok(None);
                    };
                    Ok(Some(v * self.unit_factor(uid, depth + 1)?.1))
                })()?;
                let known = match name.to_ascii_uppercase().as_str() {
                    "FOOT" => Some(0.3048),
                    "INCH" => Some(0.0254),
                    "SQUARE FOOT" => Some(0.3048 * 0.3048),
                    "CUBIC FOOT" => Some(0.3048f64.powi(3)),
                    "POUND" => Some(0.453_592_37),
                    _ => None,
                };
                let f = from_factor.or(known).ok_or_else(|| {
                    unit_err(format!(
                        "IfcConversionBasedUnit `{name}` ({kind}) has no usable ConversionFactor; expected an IfcMeasureWithUnit on an IfcSIUnit"
                    ))
                })?;
                if !(f.is_finite() && f > 0.0) {
                    return Err(unit_err(format!(
                        "conversion factor {f} of `{name}` is not positive"
                    )));
                }
                Ok((kind, f))
            }
            "IFCDERIVEDUNIT" | "IFCMONETARYUNIT" => Ok((String::new(), 1.0)),
            other => Err(unit_err(format!("unexpected unit entity {other}"))),
        }
    }

    fn read_units(&mut self) -> R<()> {
        let Some((pid, project)) = self
            .f
            .entities
            .iter()
            .find(|(_, e)| e.type_name == "IFCPROJECT")
            .map(|(i, e)| (*i, e))
        else {
            return Ok(());
        };
        let Some((_, ua)) = self.get_ref(project.arg(8)) else {
            let _ = pid;
            return Ok(());
        };
        for u in ua.arg(0).as_list() {
            let Some(uid) = u.as_ref_id() else { continue };
            let (kind, f) = self.si_unit_factor(uid)?;
            match kind.as_str() {
                "LENGTHUNIT" => self.units.length = f,
                "AREAUNIT" => self.units.area = f,
                "VOLUMEUNIT" => self.units.volume = f,
                "MASSUNIT" => self.units.mass = f,
                "TIMEUNIT" => self.units.time = f,
                _ => {}
            }
        }
        Ok(())
    }

    fn map_conversion(&self) -> R<Option<MapConversion>> {
        let mut found: Vec<(&u64, &Entity)> = self
            .f
            .entities
            .iter()
            .filter(|(_, e)| e.type_name == "IFCMAPCONVERSION")
            .collect();
        found.sort_by_key(|(i, _)| **i);
        let Some((&id, e)) = found.first().copied() else {
            return Ok(None);
        };
        let map_unit_m = match self.get_ref(e.arg(1)) {
            Some((_, crs)) => match crs.arg(6).as_ref_id() {
                Some(u) => self.si_unit_factor(u)?.1,
                None => self.units.length,
            },
            None => self.units.length,
        };
        Ok(Some(MapConversion {
            eastings: self.num_arg(id, e, 2, "Eastings")?,
            northings: self.num_arg(id, e, 3, "Northings")?,
            orthogonal_height: self.num_arg(id, e, 4, "OrthogonalHeight")?,
            x_axis_abscissa: e.arg(5).as_f64().unwrap_or(1.0),
            x_axis_ordinate: e.arg(6).as_f64().unwrap_or(0.0),
            scale: e.arg(7).as_f64().unwrap_or(1.0),
            scale_given: e.arg(7).as_f64().is_some(),
            map_unit_m,
        }))
    }

    fn quantity(&self, id: u64, set: &str) -> R<Option<Quantity>> {
        let e = self.get(id)?;
        let (kind, default) = match e.type_name.as_str() {
            "IFCQUANTITYLENGTH" => (QuantityKind::Length, self.units.length),
            "IFCQUANTITYAREA" => (QuantityKind::Area, self.units.area),
            "IFCQUANTITYVOLUME" => (QuantityKind::Volume, self.units.volume),
            "IFCQUANTITYWEIGHT" => (QuantityKind::Weight, self.units.mass),
            "IFCQUANTITYCOUNT" => (QuantityKind::Count, 1.0),
            "IFCQUANTITYTIME" => (QuantityKind::Time, self.units.time),
            _ => return Ok(None),
        };
        let factor = match e.arg(2).as_ref_id() {
            Some(u) => self.si_unit_factor(u)?.1,
            None => default,
        };
        let value = self.num_arg(id, e, 3, "value")?;
        Ok(Some(Quantity {
            set: set.to_string(),
            name: e.arg(0).as_str().unwrap_or("").to_string(),
            kind,
            value: value * factor,
        }))
    }

    fn material_names(&self, v: &Value, out: &mut Vec<String>, depth: usize) -> R<()> {
        let Some((_, e)) = self.get_ref(v) else {
            return Ok(());
        };
        if depth > 8 {
            return Ok(());
        }
        let mut push = |s: Option<&str>| {
            if let Some(s) = s {
                if !s.is_empty() && !out.iter().any(|o| o == s) {
                    out.push(s.to_string());
                }
            }
        };
        match e.type_name.as_str() {
            "IFCMATERIAL" => push(e.arg(0).as_str()),
            "IFCMATERIALLAYERSETUSAGE" | "IFCMATERIALPROFILESETUSAGE" => {
                self.material_names(e.arg(0), out, depth + 1)?
            }
            "IFCMATERIALLAYERSET" => {
                for l in e.arg(0).as_list() {
                    self.material_names(l, out, depth + 1)?;
                }
            }
            "IFCMATERIALLAYER" => self.material_names(e.arg(0), out, depth + 1)?,
            "IFCMATERIALLIST" => {
                for m in e.arg(0).as_list() {
                    self.material_names(m, out, depth + 1)?;
                }
            }
            "IFCMATERIALCONSTITUENTSET" | "IFCMATERIALPROFILESET" => {
                for c in e.arg(2).as_list() {
                    self.material_names(c, out, depth + 1)?;
                }
            }
            "IFCMATERIALCONSTITUENT" | "IFCMATERIALPROFILE" => {
                self.material_names(e.arg(2), out, depth + 1)?
            }
            _ => {}
        }
        Ok(())
    }
}

fn prefix_factor(p: &str) -> Option<f64> {
    Some(match p {
        "EXA" => 1e18,
        "PETA" => 1e15,
        "TERA" => 1e12,
        "GIGA" => 1e9,
        "MEGA" => 1e6,
        "KILO" => 1e3,
        "HECTO" => 1e2,
        "DECA" => 1e1,
        "DECI" => 1e-1,
        "CENTI" => 1e-2,
        "MILLI" => 1e-3,
        "MICRO" => 1e-6,
        "NANO" => 1e-9,
        "PICO" => 1e-12,
        "FEMTO" => 1e-15,
        "ATTO" => 1e-18,
        _ => return None,
    })
}

/// Reads everything this crate uses from a parsed STEP file.
pub fn read(f: &StepFile) -> R<IfcContent> {
    let mut r = Reader {
        f,
        units: Units::default(),
        placements: HashMap::new(),
    };
    r.read_units()?;
    let map_conversion = r.map_conversion()?;

    let mut ids: Vec<u64> = f.entities.keys().copied().collect();
    ids.sort_unstable();

    // Relations, gathered per related object id.
    let mut quantities: HashMap<u64, Vec<Quantity>> = HashMap::new();
    let mut materials: HashMap<u64, Vec<String>> = HashMap::new();
    let mut storey: HashMap<u64, String> = HashMap::new();
    let mut group: HashMap<u64, String> = HashMap::new();
    let mut type_of: HashMap<u64, u64> = HashMap::new();
    // Decomposition (IfcRelAggregates / IfcRelNests): part -> whole.
    let mut whole_of: HashMap<u64, u64> = HashMap::new();
    for &id in &ids {
        let e = &f.entities[&id];
        let related = |i: usize| -> Vec<u64> {
            e.arg(i)
                .as_list()
                .iter()
                .filter_map(Value::as_ref_id)
                .collect()
        };
        match e.type_name.as_str() {
            "IFCRELDEFINESBYPROPERTIES" => {
                let defs: Vec<&Value> = match e.arg(5) {
                    Value::List(l) => l.iter().collect(),
                    v => vec![v],
                };
                for d in defs {
                    let Some((qid, q)) = r.get_ref(d) else {
                        continue;
                    };
                    if q.type_name != "IFCELEMENTQUANTITY" {
                        continue;
                    }
                    let set = q.arg(2).as_str().unwrap_or("").to_string();
                    let mut qs = Vec::new();
                    for qv in q.arg(5).as_list() {
                        let Some(qi) = qv.as_ref_id() else {
                            return Err(bad(qid, q, "quantity is not a reference"));
                        };
                        if let Some(x) = r.quantity(qi, &set)? {
                            qs.push(x);
                        }
                    }
                    for o in related(4) {
                        quantities.entry(o).or_default().extend(qs.iter().cloned());
                    }
                }
            }
            "IFCRELASSOCIATESMATERIAL" => {
                let mut names = Vec::new();
                r.material_names(e.arg(5), &mut names, 0)?;
                for o in related(4) {
                    let v = materials.entry(o).or_default();
                    for n in &names {
                        if !v.contains(n) {
                            v.push(n.clone());
                        }
                    }
                }
            }
            "IFCRELCONTAINEDINSPATIALSTRUCTURE" => {
                if let Some((_, s)) = r.get_ref(e.arg(5)) {
                    let name = s.arg(2).as_str().unwrap_or("").to_string();
                    for o in related(4) {
                        storey.entry(o).or_insert_with(|| name.clone());
                    }
                }
            }
            "IFCRELASSIGNSTOGROUP" => {
                if let Some((_, g)) = r.get_ref(e.arg(6)) {
                    let name = g.arg(2).as_str().unwrap_or("").to_string();
                    for o in related(4) {
                        group.entry(o).or_insert_with(|| name.clone());
                    }
                }
            }
            "IFCRELAGGREGATES" | "IFCRELNESTS" => {
                if let Some(whole) = e.arg(4).as_ref_id() {
                    for part in related(5) {
                        whole_of.entry(part).or_insert(whole);
                    }
                }
            }
            "IFCRELDEFINESBYTYPE" => {
                if let Some(t) = e.arg(5).as_ref_id() {
                    for o in related(4) {
                        type_of.insert(o, t);
                    }
                }
            }
            _ => {}
        }
    }

    let mut elements = Vec::new();
    for &id in &ids {
        let e = &f.entities[&id];
        let Some(ifc_type) = element_type_name(f, e) else {
            continue;
        };
        let global_id = e
            .arg(0)
            .as_str()
            .ok_or_else(|| bad(id, e, "GlobalId missing"))?
            .to_string();
        let name = e.arg(2).as_str().unwrap_or("").to_string();
        let (mut mesh, mut volume, mut note) = (Mesh::default(), None, None);
        let placement = match e.arg(5).as_ref_id() {
            Some(p) => r.placement(p, 0),
            None => Ok(Affine::IDENTITY),
        };
        match placement.and_then(|pl| Ok((pl, r.body(e.arg(6))?))) {
            Ok((pl, solids)) => {
                let to_m = Affine::scaling(r.units.length).then_after(&pl);
                let mut v = 0.0;
                for mut s in solids {
                    s.transform(&to_m);
                    v += s.signed_volume().abs();
                    mesh.append(&s);
                }
                if !mesh.triangles.is_empty() {
                    volume = Some(v);
                }
            }
            Err(err) => note = Some(err.to_string()),
        }
        let mut mats = materials.remove(&id).unwrap_or_default();
        if mats.is_empty() {
            if let Some(t) = type_of.get(&id) {
                mats = materials.get(t).cloned().unwrap_or_default();
            }
        }
        elements.push(RawElement {
            id,
            global_id,
            ifc_type,
            name,
            mesh,
            mesh_volume_m3: volume,
            geometry_note: note,
            quantities: quantities.remove(&id).unwrap_or_default(),
            materials: mats,
            storey: storey.remove(&id),
            group: group.remove(&id),
            whole: None,
            parts: 0,
        });
    }
    link_parts(&mut elements, &whole_of);
    Ok(IfcContent {
        schema: f.schema.first().cloned().unwrap_or_default(),
        units: r.units,
        map_conversion,
        elements,
    })
}

/// Links parts to their wholes among the elements (a whole that is not an element, e.g. a
/// storey, does not count) and lets a part inherit the whole's storey, group and materials
/// when it has none (containment is usually stated on the assembly only).
fn link_parts(elements: &mut [RawElement], whole_of: &HashMap<u64, u64>) {
    let index: HashMap<u64, usize> = elements
        .iter()
        .enumerate()
        .map(|(i, e)| (e.id, i))
        .collect();
    for i in 0..elements.len() {
        // Nearest whole that is an element, following nested decompositions (bounded).
        let mut at = elements[i].id;
        let mut whole = None;
        for _ in 0..64 {
            match whole_of.get(&at) {
                Some(&w) if index.contains_key(&w) => {
                    whole = Some(index[&w]);
                    break;
                }
                Some(&w) => at = w,
                None => break,
            }
        }
        let Some(w) = whole.filter(|&w| w != i) else {
            continue;
        };
        elements[w].parts += 1;
        let (gid, storey, group, materials) = {
            let we = &elements[w];
            (
                we.global_id.clone(),
                we.storey.clone(),
                we.group.clone(),
                we.materials.clone(),
            )
        };
        let part = &mut elements[i];
        part.whole = Some(gid);
        if part.storey.is_none() {
            part.storey = storey;
        }
        if part.group.is_none() {
            part.group = group;
        }
        if part.materials.is_empty() {
            part.materials = materials;
        }
    }
}

/// Products that are not physical elements (spatial structure, voids, annotations, ports…).
const NOT_ELEMENTS: &[&str] = &[
    "IFCSITE",
    "IFCBUILDING",
    "IFCBUILDINGSTOREY",
    "IFCSPACE",
    "IFCSPATIALZONE",
    "IFCEXTERNALSPATIALELEMENT",
    "IFCOPENINGELEMENT",
    "IFCOPENINGSTANDARDCASE",
    "IFCVOIDINGFEATURE",
    "IFCPROJECTIONELEMENT",
    "IFCSURFACEFEATURE",
    "IFCVIRTUALELEMENT",
    "IFCANNOTATION",
    "IFCGRID",
    "IFCDISTRIBUTIONPORT",
    "IFCPORT",
    "IFCPROXY",
    "IFCALIGNMENT",
    "IFCREFERENT",
    "IFCFACILITY",
    "IFCFACILITYPART",
    "IFCBRIDGE",
    "IFCBRIDGEPART",
    "IFCROAD",
    "IFCROADPART",
    "IFCRAILWAY",
    "IFCRAILWAYPART",
    "IFCMARINEFACILITY",
    "IFCMARINEPART",
    "IFCLINEARELEMENT",
    "IFCSTRUCTURALCURVEMEMBER",
    "IFCSTRUCTURALSURFACEMEMBER",
    "IFCSTRUCTURALPOINTCONNECTION",
];

/// IfcElement subtypes in schema spelling (the upper-case form is looked up).
const ELEMENT_NAMES: &[&str] = &[
    "IfcBeam",
    "IfcBeamStandardCase",
    "IfcBuildingElementProxy",
    "IfcBuildingElementPart",
    "IfcChimney",
    "IfcColumn",
    "IfcColumnStandardCase",
    "IfcCovering",
    "IfcCurtainWall",
    "IfcDoor",
    "IfcDoorStandardCase",
    "IfcFooting",
    "IfcMember",
    "IfcMemberStandardCase",
    "IfcPile",
    "IfcPlate",
    "IfcPlateStandardCase",
    "IfcRailing",
    "IfcRamp",
    "IfcRampFlight",
    "IfcRoof",
    "IfcShadingDevice",
    "IfcSlab",
    "IfcSlabStandardCase",
    "IfcSlabElementedCase",
    "IfcStair",
    "IfcStairFlight",
    "IfcWall",
    "IfcWallStandardCase",
    "IfcWallElementedCase",
    "IfcWindow",
    "IfcWindowStandardCase",
    "IfcElementAssembly",
    "IfcDiscreteAccessory",
    "IfcFastener",
    "IfcMechanicalFastener",
    "IfcReinforcingBar",
    "IfcReinforcingMesh",
    "IfcTendon",
    "IfcTendonAnchor",
    "IfcFurnishingElement",
    "IfcFurniture",
    "IfcSystemFurnitureElement",
    "IfcGeographicElement",
    "IfcTransportElement",
    "IfcCivilElement",
    "IfcEarthworksFill",
    "IfcCourse",
    "IfcPavement",
    "IfcKerb",
    "IfcDeepFoundation",
    "IfcCaissonFoundation",
    "IfcRail",
    "IfcTrackElement",
    "IfcBearing",
    "IfcSign",
    "IfcSignal",
    "IfcVibrationIsolator",
    "IfcVibrationDamper",
    "IfcDistributionElement",
    "IfcDistributionFlowElement",
    "IfcDistributionControlElement",
    "IfcFlowTerminal",
    "IfcFlowSegment",
    "IfcFlowFitting",
    "IfcFlowController",
    "IfcFlowMovingDevice",
    "IfcFlowStorageDevice",
    "IfcFlowTreatmentDevice",
    "IfcEnergyConversionDevice",
    "IfcElectricDistributionBoard",
    "IfcElectricDistributionPoint",
    "IfcElectricAppliance",
    "IfcElectricGenerator",
    "IfcElectricMotor",
    "IfcElectricTimeControl",
    "IfcElectricFlowStorageDevice",
    "IfcTransformer",
    "IfcSwitchingDevice",
    "IfcProtectiveDevice",
    "IfcProtectiveDeviceTrippingUnit",
    "IfcCableSegment",
    "IfcCableCarrierSegment",
    "IfcCableFitting",
    "IfcCableCarrierFitting",
    "IfcJunctionBox",
    "IfcLamp",
    "IfcLightFixture",
    "IfcOutlet",
    "IfcSensor",
    "IfcActuator",
    "IfcAlarm",
    "IfcController",
    "IfcUnitaryControlElement",
    "IfcPipeSegment",
    "IfcPipeFitting",
    "IfcDuctSegment",
    "IfcDuctFitting",
    "IfcPump",
    "IfcFan",
    "IfcValve",
    "IfcTank",
    "IfcBoiler",
    "IfcChiller",
    "IfcCommunicationsAppliance",
    "IfcSolarDevice",
    "IfcBurner",
    "IfcCoil",
    "IfcCompressor",
    "IfcCondenser",
    "IfcCoolingTower",
    "IfcEngine",
    "IfcHeatExchanger",
    "IfcUnitaryEquipment",
    "IfcAirTerminal",
    "IfcAudioVisualAppliance",
    "IfcFireSuppressionTerminal",
    "IfcFlowMeter",
    "IfcSanitaryTerminal",
    "IfcSpaceHeater",
    "IfcStackTerminal",
    "IfcWasteTerminal",
    "IfcDamper",
    "IfcFilter",
    "IfcInterceptor",
    "IfcDuctSilencer",
    "IfcLiquidTerminal",
    "IfcMobileTelecommunicationsAppliance",
];

/// The schema spelling of an element's class, or `None` when `e` is not a physical element:
/// a known IfcElement subtype, or any other product with a GlobalId, a local placement and a
/// shape that is not on the non-element list (spelled `Ifc` + lower case then).
fn element_type_name(f: &StepFile, e: &Entity) -> Option<String> {
    let t = e.type_name.as_str();
    if let Some(n) = ELEMENT_NAMES.iter().find(|n| n.eq_ignore_ascii_case(t)) {
        return Some((*n).to_string());
    }
    if !t.starts_with("IFC") || NOT_ELEMENTS.contains(&t) || t.starts_with("IFCSTRUCTURAL") {
        return None;
    }
    let gid_ok = e.arg(0).as_str().is_some_and(|s| s.len() == 22);
    let placed = e
        .arg(5)
        .as_ref_id()
        .and_then(|p| f.get(p))
        .is_some_and(|p| p.type_name == "IFCLOCALPLACEMENT");
    let shaped = e
        .arg(6)
        .as_ref_id()
        .and_then(|p| f.get(p))
        .is_some_and(|p| p.type_name == "IFCPRODUCTDEFINITIONSHAPE");
    (gid_ok && placed && shaped).then(|| format!("Ifc{}", t[3..].to_ascii_lowercase()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mc(scale: Option<f64>, map_unit_m: f64) -> MapConversion {
        MapConversion {
            eastings: 1000.0,
            northings: 2000.0,
            orthogonal_height: 10.0,
            x_axis_abscissa: 0.0,
            x_axis_ordinate: 1.0, // model x points north: 90°
            scale: scale.unwrap_or(1.0),
            scale_given: scale.is_some(),
            map_unit_m,
        }
    }

    #[test]
    fn map_conversion_units_and_scale() {
        // Metre project, metre CRS: model (1, 0, 0) m rotates to (0, 1, 0), plus E/N/H.
        let p = mc(Some(1.0), 1.0).to_crs(1.0).apply([1.0, 0.0, 2.0]);
        assert!((p[0] - 1000.0).abs() < 1e-9 && (p[1] - 2001.0).abs() < 1e-9);
        assert!((p[2] - 12.0).abs() < 1e-9);
        // Millimetre project, metre CRS, Scale 0.001 as the spec asks: same metres.
        let q = mc(Some(0.001), 1.0).to_crs(0.001).apply([1.0, 0.0, 2.0]);
        assert!((q[1] - 2001.0).abs() < 1e-9);
        // Scale omitted: metres to metres as well.
        let r = mc(None, 1.0).to_crs(0.001).apply([1.0, 0.0, 2.0]);
        assert!((r[1] - 2001.0).abs() < 1e-9);
        // Scale 0.5 stated in a metre model: 1 m -> 0.5 m.
        let s = mc(Some(0.5), 1.0).to_crs(1.0).apply([1.0, 0.0, 0.0]);
        assert!((s[1] - 2000.5).abs() < 1e-9);
    }

    #[test]
    fn si_prefixes() {
        assert_eq!(prefix_factor("MILLI"), Some(1e-3));
        assert_eq!(prefix_factor("BOGUS"), None);
    }

    #[test]
    fn an_axis_along_x_without_ref_direction_takes_the_spec_fallback() {
        // FirstProjAxis(Z = (1,0,0), no Arg) = (0,0,1): x is up, y = z × x = (0,1,0)·…
        let x = super::first_proj_axis([1.0, 0.0, 0.0], [1.0, 0.0, 0.0], true).unwrap();
        assert_eq!(x, [0.0, 0.0, 1.0]);
        // A stated RefDirection parallel to the axis stays an error.
        assert!(super::first_proj_axis([1.0, 0.0, 0.0], [1.0, 0.0, 0.0], false).is_none());
    }

    #[test]
    fn a_mirrored_mapped_item_lands_on_the_mirror_side() {
        // IfcCartesianTransformationOperator3D with Axis2 = (0,-1,0): y flips (IfcOpenShell
        // places such an instance at y ∈ [-2.5, -1.5] for a unit box at y ∈ [1.5, 2.5]).
        let text = "ISO-10303-21;HEADER;FILE_DESCRIPTION((''),'2;1');FILE_NAME('','',(''),(''),'','','');FILE_SCHEMA(('IFC4'));ENDSEC;DATA;\n#1=IFCDIRECTION((0.,-1.,0.));\n#2=IFCCARTESIANPOINT((0.,0.,0.));\n#3=IFCCARTESIANTRANSFORMATIONOPERATOR3D($,#1,#2,$,$);\nENDSEC;END-ISO-10303-21;";
        let f = crate::step::parse(text.as_bytes()).unwrap();
        let r = Reader {
            f: &f,
            units: Units::default(),
            placements: HashMap::new(),
        };
        let a = r
            .transformation_operator(&crate::step::Value::Ref(3))
            .unwrap();
        let p = a.apply([0.0, 2.0, 0.0]);
        assert!((p[1] + 2.0).abs() < 1e-12, "{p:?}");
    }

    fn raw(id: u64, gid: &str) -> RawElement {
        RawElement {
            id,
            global_id: gid.into(),
            ifc_type: "IfcMember".into(),
            name: String::new(),
            mesh: Mesh::default(),
            mesh_volume_m3: None,
            geometry_note: None,
            quantities: Vec::new(),
            materials: Vec::new(),
            storey: None,
            group: None,
            whole: None,
            parts: 0,
        }
    }

    #[test]
    fn parts_point_at_their_assembly_and_inherit_its_storey_and_material() {
        // #10 an IfcElementAssembly (a gantry) in storey "Yard" of steel; #11, #12 its
        // members; #13 a part of a whole that is not an element (a storey, #99): no whole.
        let mut gantry = raw(10, "G");
        gantry.ifc_type = "IfcElementAssembly".into();
        gantry.storey = Some("Yard".into());
        gantry.materials = vec!["Steel S355".into()];
        let mut els = vec![gantry, raw(11, "M1"), raw(12, "M2"), raw(13, "X")];
        let whole_of: HashMap<u64, u64> = [(11, 10), (12, 10), (13, 99)].into_iter().collect();
        link_parts(&mut els, &whole_of);
        assert_eq!(els[0].parts, 2);
        assert_eq!(els[1].whole.as_deref(), Some("G"));
        assert_eq!(els[2].storey.as_deref(), Some("Yard"));
        assert_eq!(els[2].materials, vec!["Steel S355".to_string()]);
        assert_eq!(els[3].whole, None);
        assert_eq!(els[3].parts, 0);
    }
}
