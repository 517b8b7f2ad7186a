"""Writes hil-sim/scenarios/progress.ifc, the design model of the `progress` scenario (issue 14):
a small substation bay on the 40 x 30 m plot of `calm`, IFC4 in metres, site frame = model
frame. 14 elements of 6 kinds: two slabs, two walls (each hides a plinth from the cameras on
its far side), four columns, a gantry beam, a transformer, a cabinet, two plinths and a buried
footing (below grade: no camera can see it).

    PYTHONPATH=$SITE_VISION_PY_READERS python3 hil-sim/scenarios/progress_model.py  (scripts/setup)

Uses the design tests' schema-checked writer (design/tests/ifc_models.py); GlobalIds are
fixed so the scenario's [[build]] schedule can name them.
"""

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "design", "tests"))
from ifc_models import Builder  # noqa: E402

# (GlobalId, IFC class, name, min corner, max corner): boxes in metres, site frame.
ELEMENTS = [
    ("0PRG_SLAB_S1__________", "IfcSlab", "Slab S1", (8.0, 7.0, 0.0), (18.0, 13.0, 0.3)),
    ("0PRG_SLAB_S2__________", "IfcSlab", "Slab S2", (22.0, 7.0, 0.0), (30.0, 12.0, 0.3)),
    ("0PRG_WALL_W1__________", "IfcWall", "Wall W1", (8.0, 16.0, 0.0), (18.0, 16.3, 3.0)),
    ("0PRG_WALL_W2__________", "IfcWall", "Wall W2", (19.7, 7.0, 0.0), (20.0, 13.0, 3.0)),
    ("0PRG_COL_C1___________", "IfcColumn", "Column C1", (23.0, 18.0, 0.0), (23.4, 18.4, 4.0)),
    ("0PRG_COL_C2___________", "IfcColumn", "Column C2", (26.0, 18.0, 0.0), (26.4, 18.4, 4.0)),
    ("0PRG_COL_C3___________", "IfcColumn", "Column C3", (29.0, 18.0, 0.0), (29.4, 18.4, 4.0)),
    ("0PRG_COL_C4___________", "IfcColumn", "Column C4", (32.0, 18.0, 0.0), (32.4, 18.4, 4.0)),
    ("0PRG_BEAM_B1__________", "IfcBeam", "Gantry beam B1", (23.0, 18.0, 4.0), (32.4, 18.4, 4.5)),
    ("0PRG_TRAFO_T1_________", "IfcTransformer", "Transformer T1", (24.7, 8.6, 0.3), (27.3, 10.4, 2.7)),
    ("0PRG_CAB_K1___________", "IfcElectricDistributionBoard", "Cabinet K1", (12.0, 9.0, 0.3), (13.2, 9.8, 2.5)),
    ("0PRG_PLINTH_P1________", "IfcFooting", "Plinth P1", (12.0, 16.8, 0.0), (14.0, 17.8, 0.6)),
    ("0PRG_PLINTH_P2________", "IfcFooting", "Plinth P2", (20.6, 9.0, 0.0), (22.0, 10.4, 0.7)),
    ("0PRG_FOOT_F1__________", "IfcFooting", "Footing F1 (buried)", (33.0, 8.0, -1.2), (35.0, 10.0, -0.2)),
]


def main():
    b = Builder("IFC4", None)
    site_pl = b.place(None, (0.0, 0.0, 0.0))
    site = b.spatial("IfcSite", "Site", site_pl, b.project)
    bld_pl = b.place(site_pl, (0.0, 0.0, 0.0))
    bld = b.spatial("IfcBuilding", "Substation bay", bld_pl, site)
    ground_pl = b.place(bld_pl, (0.0, 0.0, 0.0))
    ground = b.spatial("IfcBuildingStorey", "Ground", ground_pl, bld)
    concrete = b.material("Concrete C30/37")
    steel = b.material("Steel S355")
    for gid, cls, name, lo, hi in ELEMENTS:
        size = [h - l for l, h in zip(lo, hi)]
        centre = ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2)
        shape = b.shape([b.extrude(b.rect(size[0], size[1]), size[2])])
        vol = size[0] * size[1] * size[2]
        qto = ("Qto_" + cls[3:] + "BaseQuantities", {"NetVolume": ("IfcQuantityVolume", vol)})
        mat = steel if cls in ("IfcColumn", "IfcBeam", "IfcTransformer", "IfcElectricDistributionBoard") else concrete
        e = b.element(cls, name, b.place(ground_pl, (centre[0], centre[1], lo[2])), shape, ground, qto, mat)
        e.GlobalId = gid
    b.f.write(os.path.join(HERE, "progress.ifc"))


if __name__ == "__main__":
    main()
