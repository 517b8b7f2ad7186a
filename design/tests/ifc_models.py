"""Independent writer and reader for the design crate's tests (IfcOpenShell, PyPI).

  write DIR          writes DIR/ifc2x3_mm.ifc (IFC2x3, millimetres) and DIR/ifc4_m.ifc
                     (IFC4, metres, IfcMapConversion)
  dump IFC JSON      every IfcElement: GlobalId, type, quantities in SI, world-frame
                     vertices (metres) and mesh volume from ifcopenshell.geom, plus the
                     IfcMapConversion as read by IfcOpenShell
  psets IFC JSON     the SiteVision_Progress property set per GlobalId
                     (ifcopenshell.util.element.get_psets) and the schema validation errors

Entities are created with IfcOpenShell's own schema-checked constructors (by attribute
name), so a wrong attribute order in our Rust reader cannot be mirrored here.
"""

import json
import math
import sys

try:
    import ifcopenshell
    import ifcopenshell.geom
    import ifcopenshell.guid
    import ifcopenshell.util.element
    import ifcopenshell.util.unit
    import ifcopenshell.validate
except ImportError as e:  # pragma: no cover - message read by the Rust test
    sys.stderr.write(f"IfcOpenShell missing ({e}): run scripts/setup and eval its output\n")
    sys.exit(3)


class Builder:
    def __init__(self, schema, length_prefix):
        self.f = ifcopenshell.file(schema=schema)
        self.schema = schema
        f = self.f
        self.oh = None
        if schema == "IFC2X3":
            person = f.create_entity("IfcPerson", FamilyName="Tester")
            org = f.create_entity("IfcOrganization", Name="Site Vision")
            pao = f.create_entity("IfcPersonAndOrganization", ThePerson=person, TheOrganization=org)
            app = f.create_entity(
                "IfcApplication", ApplicationDeveloper=org, Version="1", ApplicationFullName="design tests",
                ApplicationIdentifier="sv-design")
            self.oh = f.create_entity(
                "IfcOwnerHistory", OwningUser=pao, OwningApplication=app, ChangeAction="ADDED",
                CreationDate=1700000000)
        units = [
            f.create_entity("IfcSIUnit", UnitType="LENGTHUNIT", Prefix=length_prefix, Name="METRE"),
            f.create_entity("IfcSIUnit", UnitType="AREAUNIT", Name="SQUARE_METRE"),
            f.create_entity("IfcSIUnit", UnitType="VOLUMEUNIT", Name="CUBIC_METRE"),
            f.create_entity("IfcSIUnit", UnitType="MASSUNIT", Prefix="KILO", Name="GRAM"),
            f.create_entity("IfcSIUnit", UnitType="PLANEANGLEUNIT", Name="RADIAN"),
        ]
        self.ctx = f.create_entity(
            "IfcGeometricRepresentationContext", ContextIdentifier="Model", ContextType="Model",
            CoordinateSpaceDimension=3, Precision=1e-5, WorldCoordinateSystem=self.axis((0, 0, 0)))
        self.project = f.create_entity(
            "IfcProject", GlobalId=self.gid(), OwnerHistory=self.oh, Name="Substation",
            RepresentationContexts=[self.ctx], UnitsInContext=f.create_entity("IfcUnitAssignment", Units=units))

    def gid(self):
        return ifcopenshell.guid.new()

    def pt(self, p):
        return self.f.create_entity("IfcCartesianPoint", Coordinates=[float(x) for x in p])

    def dir(self, d):
        return self.f.create_entity("IfcDirection", DirectionRatios=[float(x) for x in d])

    def axis(self, loc, z=None, x=None):
        return self.f.create_entity(
            "IfcAxis2Placement3D", Location=self.pt(loc), Axis=self.dir(z) if z else None,
            RefDirection=self.dir(x) if x else None)

    def place(self, rel, loc, z=None, x=None):
        return self.f.create_entity("IfcLocalPlacement", PlacementRelTo=rel, RelativePlacement=self.axis(loc, z, x))

    def rect(self, xd, yd, centre=(0.0, 0.0)):
        pos = self.f.create_entity("IfcAxis2Placement2D", Location=self.pt(centre))
        return self.f.create_entity("IfcRectangleProfileDef", ProfileType="AREA", Position=pos, XDim=float(xd), YDim=float(yd))

    def circle(self, r):
        pos = self.f.create_entity("IfcAxis2Placement2D", Location=self.pt((0.0, 0.0)))
        return self.f.create_entity("IfcCircleProfileDef", ProfileType="AREA", Position=pos, Radius=float(r))

    def poly_profile(self, pts):
        pl = self.f.create_entity("IfcPolyline", Points=[self.pt(p) for p in pts + [pts[0]]])
        return self.f.create_entity("IfcArbitraryClosedProfileDef", ProfileType="AREA", OuterCurve=pl)

    def extrude(self, profile, depth, pos=None, d=(0, 0, 1)):
        return self.f.create_entity(
            "IfcExtrudedAreaSolid", SweptArea=profile, Position=pos or self.axis((0, 0, 0)),
            ExtrudedDirection=self.dir(d), Depth=float(depth))

    def brep(self, faces):
        fs = []
        for loop in faces:
            pl = self.f.create_entity("IfcPolyLoop", Polygon=[self.pt(p) for p in loop])
            fs.append(self.f.create_entity("IfcFace", Bounds=[self.f.create_entity("IfcFaceOuterBound", Bound=pl, Orientation=True)]))
        return self.f.create_entity("IfcFacetedBrep", Outer=self.f.create_entity("IfcClosedShell", CfsFaces=fs))

    def shape(self, items, kind="SweptSolid"):
        rep = self.f.create_entity(
            "IfcShapeRepresentation", ContextOfItems=self.ctx, RepresentationIdentifier="Body",
            RepresentationType=kind, Items=items)
        return self.f.create_entity("IfcProductDefinitionShape", Representations=[rep])

    def spatial(self, cls, name, placement, parent):
        e = self.f.create_entity(cls, GlobalId=self.gid(), OwnerHistory=self.oh, Name=name,
                                 ObjectPlacement=placement, CompositionType="ELEMENT")
        self.f.create_entity("IfcRelAggregates", GlobalId=self.gid(), OwnerHistory=self.oh,
                             RelatingObject=parent, RelatedObjects=[e])
        return e

    def element(self, cls, name, placement, shape, storey, qto=None, material=None):
        extra = {"PredefinedType": "PAD_FOOTING"} if cls == "IfcFooting" else {}
        e = self.f.create_entity(cls, GlobalId=self.gid(), OwnerHistory=self.oh, Name=name,
                                 ObjectPlacement=placement, Representation=shape, **extra)
        self.f.create_entity("IfcRelContainedInSpatialStructure", GlobalId=self.gid(), OwnerHistory=self.oh,
                             RelatedElements=[e], RelatingStructure=storey)
        if qto:
            name, values = qto
            qs = []
            for qname, (qcls, v) in values.items():
                attr = {"IfcQuantityLength": "LengthValue", "IfcQuantityArea": "AreaValue",
                        "IfcQuantityVolume": "VolumeValue", "IfcQuantityWeight": "WeightValue",
                        "IfcQuantityCount": "CountValue"}[qcls]
                qs.append(self.f.create_entity(qcls, Name=qname, **{attr: float(v)}))
            q = self.f.create_entity("IfcElementQuantity", GlobalId=self.gid(), OwnerHistory=self.oh,
                                     Name=name, Quantities=qs)
            self.f.create_entity("IfcRelDefinesByProperties", GlobalId=self.gid(), OwnerHistory=self.oh,
                                 RelatedObjects=[e], RelatingPropertyDefinition=q)
        if material is not None:
            self.f.create_entity("IfcRelAssociatesMaterial", GlobalId=self.gid(), OwnerHistory=self.oh,
                                 RelatedObjects=[e], RelatingMaterial=material)
        return e

    def material(self, name):
        return self.f.create_entity("IfcMaterial", Name=name)

    def layer_usage(self, layers, name):
        ls = [self.f.create_entity("IfcMaterialLayer", Material=self.material(n), LayerThickness=float(t)) for n, t in layers]
        s = self.f.create_entity("IfcMaterialLayerSet", MaterialLayers=ls, LayerSetName=name)
        return self.f.create_entity("IfcMaterialLayerSetUsage", ForLayerSet=s, LayerSetDirection="AXIS2",
                                    DirectionSense="POSITIVE", OffsetFromReferenceLine=0.0)

    def clipped(self, solid, at, normal, agreement):
        plane = self.f.create_entity("IfcPlane", Position=self.axis(at, normal, None))
        half = self.f.create_entity("IfcHalfSpaceSolid", BaseSurface=plane, AgreementFlag=agreement)
        return self.f.create_entity("IfcBooleanClippingResult", Operator="DIFFERENCE", FirstOperand=solid, SecondOperand=half)

    def mapped(self, items, target_origin, axis1, kind):
        rep = self.f.create_entity("IfcShapeRepresentation", ContextOfItems=self.ctx, RepresentationIdentifier="Body",
                                   RepresentationType=kind, Items=items)
        rmap = self.f.create_entity("IfcRepresentationMap", MappingOrigin=self.axis((0, 0, 0)), MappedRepresentation=rep)
        op = self.f.create_entity("IfcCartesianTransformationOperator3D", Axis1=self.dir(axis1),
                                  LocalOrigin=self.pt(target_origin), Scale=1.0, Axis3=self.dir((0, 0, 1)))
        return self.f.create_entity("IfcMappedItem", MappingSource=rmap, MappingTarget=op)


def house_faces(w, d, h, ridge):
    """A closed prism with a 'house' cross-section in xz (eaves h, ridge), depth d along y,
    faces oriented outward."""
    front = [(0, 0, 0), (w, 0, 0), (w, 0, h), (w / 2, 0, ridge), (0, 0, h)]  # normal -y
    back = [(x, d, z) for (x, _, z) in front][::-1]  # normal +y
    faces = [front, back]
    n = len(front)
    for i in range(n):
        a, b = front[i], front[(i + 1) % n]
        faces.append([a, (a[0], d, a[2]), (b[0], d, b[2]), b])
    return faces


def build(schema, unit_prefix, s):
    """Shared substation layout; s = project length units per metre (1000 for mm)."""
    b = Builder(schema, unit_prefix)
    f = b.f
    site_pl = b.place(None, (10 * s, 5 * s, 0), (0, 0, 1), (math.cos(0.5), math.sin(0.5), 0))
    site = b.spatial("IfcSite", "Site", site_pl, b.project)
    bld_pl = b.place(site_pl, (2 * s, 0, 0))
    bld = b.spatial("IfcBuilding", "Substation", bld_pl, site)
    ground_pl = b.place(bld_pl, (0, 0, 0))
    ground = b.spatial("IfcBuildingStorey", "Ground", ground_pl, bld)
    l1_pl = b.place(bld_pl, (0, 0, 3 * s))
    l1 = b.spatial("IfcBuildingStorey", "Level 1", l1_pl, bld)
    concrete = b.material("Concrete C30/37")
    out = []
    for i, x in enumerate((0.0, 6.0)):
        shape = b.shape([b.extrude(b.rect(2 * s, 2 * s), 0.8 * s)])
        out.append(b.element("IfcFooting", f"Footing F{i + 1}", b.place(ground_pl, (x * s, 0, -0.8 * s)), shape, ground,
                             ("Qto_FootingBaseQuantities", {"NetVolume": ("IfcQuantityVolume", 3.2),
                                                            "Length": ("IfcQuantityLength", 2 * s)}), concrete))
    slab_pts = [(-1 * s, -1 * s), (8 * s, -1 * s), (8 * s, 4 * s), (3 * s, 4 * s), (3 * s, 2 * s), (-1 * s, 2 * s)]
    out.append(b.element("IfcSlab", "Ground slab", b.place(ground_pl, (0, 0, 0)),
                         b.shape([b.extrude(b.poly_profile(slab_pts), 0.25 * s)]), ground,
                         ("Qto_SlabBaseQuantities", {"NetArea": ("IfcQuantityArea", 37.0),
                                                     "NetVolume": ("IfcQuantityVolume", 9.25),
                                                     "GrossVolume": ("IfcQuantityVolume", 9.3)}),
                         b.layer_usage([("Concrete C30/37", 0.2 * s), ("Screed", 0.05 * s)], "Slab 250")))
    for i, x in enumerate((0.0, 6.0)):
        out.append(b.element("IfcColumn", f"Column C{i + 1}", b.place(ground_pl, (x * s, 0, 0.25 * s)),
                             b.shape([b.extrude(b.circle(0.2 * s), 2.75 * s)]), ground,
                             ("Qto_ColumnBaseQuantities", {"Length": ("IfcQuantityLength", 2.75 * s),
                                                           "NetVolume": ("IfcQuantityVolume", 0.3456)}), concrete))
    # Beam along local x: the extrusion's z axis is the placement's x.
    steel = b.material("Steel S355")
    beam_pos = b.axis((0, 0, 0), (1, 0, 0), (0, 1, 0))
    out.append(b.element("IfcBeam", "Beam B1", b.place(l1_pl, (0, 0, -0.25 * s)),
                         b.shape([b.extrude(b.rect(0.3 * s, 0.5 * s), 6 * s, beam_pos)]), l1,
                         ("Qto_BeamBaseQuantities", {"Length": ("IfcQuantityLength", 6 * s),
                                                     "NetVolume": ("IfcQuantityVolume", 0.9),
                                                     "NetWeight": ("IfcQuantityWeight", 7065.0)}), steel))
    # Wall with a sloped top: box 5 x 0.2 x 3 clipped by a tilted plane.
    wall_solid = b.extrude(b.rect(5 * s, 0.2 * s, (2.5 * s, 0)), 3 * s)
    n = (0.1, 0.0, 1.0)
    wall = b.clipped(wall_solid, (0, 0, 2.5 * s), n, False)
    out.append(b.element("IfcWallStandardCase" if schema == "IFC2X3" else "IfcWall", "Wall W1",
                         b.place(ground_pl, (0, 3 * s, 0.25 * s)), b.shape([wall], "Clipping"), ground,
                         ("Qto_WallBaseQuantities", {"NetSideArea": ("IfcQuantityArea", 11.25),
                                                     "Length": ("IfcQuantityLength", 5 * s),
                                                     "NetVolume": ("IfcQuantityVolume", 2.25)}),
                         b.layer_usage([("Brick", 0.2 * s)], "Wall 200")))
    # Transformer: a mapped representation (placed twice, rotated 90°) of a brep 'house'.
    house = b.brep([[tuple(c * s for c in p) for p in face] for face in house_faces(2.0, 1.5, 1.8, 2.4)])
    group = f.create_entity("IfcGroup", GlobalId=b.gid(), OwnerHistory=b.oh, Name="HV bay 1")
    tr_mat = f.create_entity("IfcMaterialList", Materials=[b.material("Steel"), b.material("Mineral oil")])
    tr = b.element("IfcBuildingElementProxy", "Transformer T1", b.place(ground_pl, (4 * s, 0.5 * s, 0.25 * s)),
                   b.shape([b.mapped([house], (0.5 * s, 0.2 * s, 0), (0, 1, 0), "Brep")], "MappedRepresentation"), ground,
                   ("Qto_BuildingElementProxyQuantities", {"NetVolume": ("IfcQuantityVolume", 6.3),
                                                           "NetWeight": ("IfcQuantityWeight", 42000.0)}), tr_mat)
    out.append(tr)
    f.create_entity("IfcRelAssignsToGroup", GlobalId=b.gid(), OwnerHistory=b.oh, RelatedObjects=[tr], RelatingGroup=group)
    return b, ground_pl, ground, out


def write(outdir):
    # IFC2x3 in millimetres, with a faceted-brep flow terminal.
    b, gpl, ground, _ = build("IFC2X3", "MILLI", 1000.0)
    box = [[(0, 0, 0), (0, 400, 0), (600, 400, 0), (600, 0, 0)],
           [(0, 0, 1200), (600, 0, 1200), (600, 400, 1200), (0, 400, 1200)],
           [(0, 0, 0), (600, 0, 0), (600, 0, 1200), (0, 0, 1200)],
           [(600, 0, 0), (600, 400, 0), (600, 400, 1200), (600, 0, 1200)],
           [(600, 400, 0), (0, 400, 0), (0, 400, 1200), (600, 400, 1200)],
           [(0, 400, 0), (0, 0, 0), (0, 0, 1200), (0, 400, 1200)]]
    b.element("IfcFlowTerminal", "Cabinet K1", b.place(gpl, (7000, 3000, 250)), b.shape([b.brep(box)], "Brep"), ground,
              None, b.material("Galvanised steel"))
    b.f.write(f"{outdir}/ifc2x3_mm.ifc")

    # IFC4 in metres, geo-referenced, with triangulated and polygonal face sets.
    b, gpl, ground, _ = build("IFC4", None, 1.0)
    f = b.f
    crs = f.create_entity("IfcProjectedCRS", Name="EPSG:25832",
                          MapUnit=f.create_entity("IfcSIUnit", UnitType="LENGTHUNIT", Name="METRE"))
    a = math.radians(10.0)
    f.create_entity("IfcMapConversion", SourceCRS=b.ctx, TargetCRS=crs, Eastings=500000.0, Northings=5400000.0,
                    OrthogonalHeight=100.0, XAxisAbscissa=math.cos(a), XAxisOrdinate=math.sin(a), Scale=1.0)
    # A tetrahedron-capped pyramid as a triangulated face set (1-based indices).
    coords = f.create_entity("IfcCartesianPointList3D", CoordList=[(0., 0., 0.), (1., 0., 0.), (1., 1., 0.), (0., 1., 0.), (0.5, 0.5, 1.5)])
    tfs = f.create_entity("IfcTriangulatedFaceSet", Coordinates=coords, Closed=True,
                          CoordIndex=[(1, 3, 2), (1, 4, 3), (1, 2, 5), (2, 3, 5), (3, 4, 5), (4, 1, 5)])
    mats = f.create_entity("IfcMaterialConstituentSet", Name="Arrester", MaterialConstituents=[
        f.create_entity("IfcMaterialConstituent", Name="Body", Material=b.material("Porcelain")),
        f.create_entity("IfcMaterialConstituent", Name="Base", Material=b.material("Aluminium"))])
    b.element("IfcElectricDistributionBoard", "Arrester A1", b.place(gpl, (-0.5, 3.5, 0.25)),
              b.shape([tfs], "Tessellation"), ground,
              ("Qto_ElectricDistributionBoardBaseQuantities", {"GrossWeight": ("IfcQuantityWeight", 350.0)}), mats)
    pcoords = f.create_entity("IfcCartesianPointList3D", CoordList=[
        (0., 0., 0.), (2., 0., 0.), (2., 1., 0.), (0., 1., 0.), (0., 0., 0.5), (2., 0., 0.5), (2., 1., 0.5), (0., 1., 0.5)])
    faces = [(1, 4, 3, 2), (5, 6, 7, 8), (1, 2, 6, 5), (2, 3, 7, 6), (3, 4, 8, 7), (4, 1, 5, 8)]
    pfs = f.create_entity("IfcPolygonalFaceSet", Coordinates=pcoords, Closed=True, Faces=[
        f.create_entity("IfcIndexedPolygonalFace", CoordIndex=fc) for fc in faces])
    b.element("IfcCableCarrierSegment", "Cable tray", b.place(gpl, (4.0, 3.3, 0.25)), b.shape([pfs], "Tessellation"),
              ground, ("Qto_CableCarrierSegmentBaseQuantities", {"Length": ("IfcQuantityLength", 2.0)}), None)
    f.write(f"{outdir}/ifc4_m.ifc")


def si_scale(f, unit_type):
    if unit_type == "MASSUNIT":
        u = ifcopenshell.util.unit.get_project_unit(f, "MASSUNIT")
        pre = {"KILO": 1.0, None: 1e-3, "MILLI": 1e-6}[getattr(u, "Prefix", None)] if u else 1.0
        return pre
    return ifcopenshell.util.unit.calculate_unit_scale(f, unit_type)


def dump(path, out):
    f = ifcopenshell.open(path)
    settings = ifcopenshell.geom.settings()
    settings.set("use-world-coords", True)
    settings.set("circle-segments", 64)
    kinds = {"IfcQuantityLength": "LENGTHUNIT", "IfcQuantityArea": "AREAUNIT", "IfcQuantityVolume": "VOLUMEUNIT",
             "IfcQuantityWeight": "MASSUNIT"}
    elements = {}
    for el in f.by_type("IfcElement"):
        shape = ifcopenshell.geom.create_shape(settings, el)
        verts = list(shape.geometry.verts)
        pts = [verts[i:i + 3] for i in range(0, len(verts), 3)]
        fa = list(shape.geometry.faces)
        vol = 0.0
        for i in range(0, len(fa), 3):
            a, b_, c = (pts[fa[i]], pts[fa[i + 1]], pts[fa[i + 2]])
            vol += (a[0] * (b_[1] * c[2] - b_[2] * c[1]) - a[1] * (b_[0] * c[2] - b_[2] * c[0])
                    + a[2] * (b_[0] * c[1] - b_[1] * c[0])) / 6.0
        qs = {}
        for rel in getattr(el, "IsDefinedBy", []) or []:
            if rel.is_a("IfcRelDefinesByProperties") and rel.RelatingPropertyDefinition.is_a("IfcElementQuantity"):
                for q in rel.RelatingPropertyDefinition.Quantities:
                    k = kinds.get(q.is_a())
                    qs[q.Name] = q[3] * (si_scale(f, k) if k else 1.0)
        elements[el.GlobalId] = {"type": el.is_a(), "name": el.Name, "quantities": qs, "vertices": pts,
                                 "volume": abs(vol)}
    mc = None
    if f.schema != "IFC2X3":
        for m in f.by_type("IfcMapConversion"):
            mc = {"eastings": m.Eastings, "northings": m.Northings, "height": m.OrthogonalHeight,
                  "abscissa": m.XAxisAbscissa, "ordinate": m.XAxisOrdinate, "scale": m.Scale or 1.0}
    with open(out, "w") as fh:
        json.dump({"schema": f.schema, "elements": elements, "map_conversion": mc}, fh)


def psets(path, out):
    f = ifcopenshell.open(path)
    res = {}
    for el in f.by_type("IfcElement"):
        p = ifcopenshell.util.element.get_psets(el).get("SiteVision_Progress")
        if p is not None:
            p = {k: v for k, v in p.items() if k != "id"}
            res[el.GlobalId] = p
    logger = ifcopenshell.validate.json_logger()
    ifcopenshell.validate.validate(f, logger)
    errors = [str(s.get("message", s)) for s in logger.statements]
    with open(out, "w") as fh:
        json.dump({"psets": res, "validation_errors": errors}, fh)


if __name__ == "__main__":
    cmd = sys.argv[1]
    if cmd == "write":
        write(sys.argv[2])
    elif cmd == "dump":
        dump(sys.argv[2], sys.argv[3])
    elif cmd == "psets":
        psets(sys.argv[2], sys.argv[3])
    else:
        sys.exit(f"unknown command {cmd}")
