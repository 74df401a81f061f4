"""MJCF scenes for the cloth tasks, built in code from parameters.

Both scenes share one layout: a table (the ``z = 0`` plane), a camera looking straight down
from ``camera_height`` whose square field of view covers ``view_size`` metres of table, a
mocap *gripper* (a small sphere that neither collides nor appears in observations) and one
``connect`` equality between the gripper and a cloth vertex body, retargeted at run time by
:mod:`tasks.cloth.primitive`. The cloth is a 2D ``flexcomp``: a square grid for the
handkerchief, a T-shaped ``type="direct"`` mesh for the t-shirt.

Simulation settings follow what was measured feasible on a 2-core CPU (DESIGN.md, "Tasks"):
``integrator="discrete"`` (implicit, unconditionally stable for flex elasticity), the CG
solver, ``dt = 0.01``, ~11x11 vertices, edge-length equalities (an inextensible cloth) plus
continuum bending elasticity, self-collision on so that folded layers stack instead of
passing through each other, shadows off (offscreen rendering on llvmpipe is much faster).

Colours are per triangle: every flex element has a material, and
:class:`tasks.cloth.render.ClothRenderer` switches each triangle between its *front* and
*back* material before every render by which side faces the camera, so both faces of the cloth show
their own colour, also in folded layers. The materials are emissive and the lights dim so
that colours are nearly independent of shading, which keeps colour segmentation simple.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: RGB colours (0..1) of the materials. Segmentation in :mod:`tasks.cloth.markers` keys on
#: these hues, so change them together.
COLORS = {
    "table": (0.62, 0.60, 0.56),
    "green": (0.10, 0.62, 0.16),
    "red": (0.82, 0.10, 0.10),
    "shirt_front": (0.20, 0.35, 0.80),  # blue shirt
    "shirt_back": (0.14, 0.26, 0.62),
    "marker_sleeve_r": (0.95, 0.85, 0.05),  # yellow
    "marker_sleeve_l": (0.95, 0.05, 0.85),  # magenta
    "marker_hem_r": (0.05, 0.90, 0.90),  # cyan
    "marker_hem_l": (0.95, 0.50, 0.05),  # orange
}


@dataclass
class SceneSpec:
    """Everything the environments need to know about a built scene, besides the model."""

    xml: str
    n_vertices: int
    elements: np.ndarray  # (nelem, 3) vertex ids, counter-clockwise seen from +z at rest
    rest_positions: np.ndarray  # (nvert, 3) world positions at rest (before perturbation)
    front_material: list[str]  # per element: material of the face that is up at rest
    back_material: list[str]  # per element: material of the face that is down at rest
    marker_vertices: dict[str, np.ndarray] = field(default_factory=dict)  # name -> vertex ids
    view_size: float = 0.7
    camera_height: float = 1.0


def _material_xml(names: list[str]) -> str:
    lines = []
    for name in names:
        r, g, b = COLORS[name]
        lines.append(
            f'    <material name="{name}" rgba="{r} {g} {b} 1" emission="0.75" '
            'specular="0" shininess="0" reflectance="0"/>'
        )
    return "\n".join(lines)


def _fovy(view_size: float, camera_height: float, cloth_z: float = 0.0) -> float:
    """Vertical field of view (degrees) so that the image spans ``view_size`` at the table."""
    return float(np.degrees(2.0 * np.arctan(0.5 * view_size / (camera_height - cloth_z))))


def _common_xml(
    *,
    body: str,
    materials: list[str],
    equality_extra: str = "",
    view_size: float,
    camera_height: float,
    table_friction: float,
    timestep: float,
    solver_iterations: int,
) -> str:
    fovy = _fovy(view_size, camera_height)
    tr, tg, tb = COLORS["table"]
    half = max(1.0, view_size)
    return f"""<mujoco model="cloth">
  <compiler autolimits="true"/>
  <option timestep="{timestep}" integrator="discrete" solver="CG" iterations="{solver_iterations}"
          tolerance="1e-6" cone="pyramidal" gravity="0 0 -9.81"/>
  <size memory="64M"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.1 0.1 0.1" specular="0 0 0"/>
    <map znear="0.01" zfar="10"/>
    <global offwidth="1024" offheight="1024"/>
  </visual>
  <asset>
    <material name="table" rgba="{tr} {tg} {tb} 1" emission="0.75" specular="0" reflectance="0"/>
    <material name="gripper" rgba="0.2 0.2 0.2 1"/>
{_material_xml(materials)}
  </asset>
  <worldbody>
    <light name="top" pos="0 0 {camera_height + 1.0}" dir="0 0 -1" directional="true"
           diffuse="0.15 0.15 0.15" specular="0 0 0" castshadow="false"/>
    <geom name="table" type="plane" size="{half} {half} 0.05" material="table"
          friction="{table_friction} 0.005 0.0001" condim="3"/>
    <camera name="top" pos="0 0 {camera_height}" xyaxes="1 0 0 0 1 0" fovy="{fovy:.6f}"/>
    <body name="gripper" mocap="true" pos="0 0 {camera_height * 0.5}">
      <geom name="gripper" type="sphere" size="0.008" material="gripper" contype="0"
            conaffinity="0" group="5"/>
    </body>
{body}
  </worldbody>
  <equality>
    <connect name="grasp" body1="gripper" body2="cloth_0" anchor="0 0 0" active="false"
             solref="0.02 1" solimp="0.95 0.99 0.001"/>
{equality_extra}
  </equality>
</mujoco>
"""


def _flexcomp_xml(
    *,
    kind_attrs: str,
    materials_attr: str,
    mass: float,
    radius: float,
    young: float,
    thickness: float,
    damping: float,
    friction: float,
    selfcollide: str,
) -> str:
    return f"""    <flexcomp name="cloth" {kind_attrs} dim="2" mass="{mass}" radius="{radius}"
              material="{materials_attr}">
      <contact condim="3" solref="0.01 1" solimp="0.95 0.99 0.0001" selfcollide="{selfcollide}"
               friction="{friction} 0.005 0.0001"/>
      <edge equality="true" solref="0.02 1"/>
      <elasticity young="{young}" poisson="0.0" thickness="{thickness}" damping="{damping}"
                  elastic2d="bend"/>
    </flexcomp>"""


def _grid_elements(nx: int, ny: int) -> np.ndarray:
    """Triangles of a grid of ``nx`` x ``ny`` vertices (index ``i*ny + j``), CCW from +z."""
    tris = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
            tris.append((a, b, c))
            tris.append((a, c, d))
    return np.asarray(tris, dtype=np.int64)


def handkerchief_scene(
    *,
    cloth_size: float = 0.3,
    vertex_count: int = 11,
    mass: float = 0.03,
    radius: float = 0.004,
    stiffness: float = 2e4,
    thickness: float = 0.002,
    damping: float = 0.002,
    friction: float = 0.8,
    table_friction: float = 0.8,
    view_size: float = 0.7,
    camera_height: float = 1.0,
    timestep: float = 0.01,
    solver_iterations: int = 60,
    selfcollide: str = "auto",
) -> SceneSpec:
    """A square cloth of ``cloth_size`` metres with ``vertex_count``² vertices, centred on the
    table, front (green) face up, back face red.

    The grid is given as a ``type="direct"`` flexcomp (not ``type="grid"``) so that the
    element list, and therefore the per-element material list, is ours and known exactly.
    """
    n = vertex_count
    xs = np.linspace(-cloth_size / 2, cloth_size / 2, n)
    pts = np.array([(x, y, radius) for x in xs for y in xs])  # index i*n + j: x_i, y_j
    elems = _grid_elements(n, n)
    front = ["green"] * len(elems)
    back = ["red"] * len(elems)
    body = _flexcomp_xml(
        kind_attrs=_direct_attrs(pts, elems),
        materials_attr=" ".join(front),
        mass=mass,
        radius=radius,
        young=stiffness,
        thickness=thickness,
        damping=damping,
        friction=friction,
        selfcollide=selfcollide,
    )
    xml = _common_xml(
        body=body,
        materials=["green", "red"],
        view_size=view_size,
        camera_height=camera_height,
        table_friction=table_friction,
        timestep=timestep,
        solver_iterations=solver_iterations,
    )
    return SceneSpec(
        xml=xml,
        n_vertices=len(pts),
        elements=elems,
        rest_positions=pts,
        front_material=front,
        back_material=back,
        view_size=view_size,
        camera_height=camera_height,
    )


def _direct_attrs(points: np.ndarray, elements: np.ndarray) -> str:
    p = " ".join(f"{v:.6f}" for v in points.reshape(-1))
    e = " ".join(str(int(v)) for v in elements.reshape(-1))
    return f'type="direct" point="{p}" element="{e}"'


def tshirt_layout(view_size: float) -> dict[str, float]:
    """Dimensions (metres) of the T-shirt, chosen so that its hem corners lie at the image
    coordinates of Algorithm 3's ``InitHemR/L = (0.675, 0.8) / (0.325, 0.8)`` and its shoulders
    near ``TargetHem`` height ``0.208``: the body is 0.35 x 0.6 of the image."""
    body_w = 0.35 * view_size
    body_h = 0.60 * view_size
    return {
        "body_w": body_w,
        "body_h": body_h,
        "hem_y": -(0.8 - 0.5) * view_size,  # image v=0.8 is below the centre: world y < 0
        "sleeve_len": 0.18 * view_size,  # out from the body side
        "sleeve_w": 0.17 * view_size,  # along y, from the shoulder down
    }


def _tshirt_mesh(view_size: float, nx_body: int, ny_body: int, n_sleeve: int):
    """Vertices and triangles of a flat T: a rectangular body grid plus two sleeve grids
    that share their inner column with the body's side columns (no seams, one sheet)."""
    lay = tshirt_layout(view_size)
    bw, bh, hem_y = lay["body_w"], lay["body_h"], lay["hem_y"]
    xs = np.linspace(-bw / 2, bw / 2, nx_body)
    ys = np.linspace(hem_y, hem_y + bh, ny_body)
    dy = ys[1] - ys[0]
    # sleeve rows: the top rows of the body, as many as fit in sleeve_w
    n_rows = max(2, round(lay["sleeve_w"] / dy) + 1)
    sleeve_rows = list(range(ny_body - n_rows, ny_body))
    index: dict[tuple[int, int], int] = {}
    pts: list[tuple[float, float]] = []

    def add(key, xy):
        if key not in index:
            index[key] = len(pts)
            pts.append(xy)
        return index[key]

    # columns are indexed globally: sleeves get columns < 0 (left) and >= nx_body (right)
    dx_s = lay["sleeve_len"] / (n_sleeve - 1) if n_sleeve > 1 else lay["sleeve_len"]
    for ci in range(nx_body):
        for rj in range(ny_body):
            add((ci, rj), (xs[ci], ys[rj]))
    for k in range(1, n_sleeve):
        for rj in sleeve_rows:
            add((-k, rj), (xs[0] - k * dx_s, ys[rj]))
            add((nx_body - 1 + k, rj), (xs[-1] + k * dx_s, ys[rj]))

    tris = []
    cols = sorted({c for c, _ in index})
    for ci in cols:
        for rj in range(ny_body - 1):
            quad = [(ci, rj), (ci + 1, rj), (ci + 1, rj + 1), (ci, rj + 1)]
            if all(q in index for q in quad):
                a, b, c, d = (index[q] for q in quad)
                tris.append((a, b, c))
                tris.append((a, c, d))
    # markers: the outermost column of quads of each sleeve, the corner quad of each hem side;
    # a triangle is painted when all three of its vertices are in its marker's set
    le, re_ = -(n_sleeve - 1), nx_body - 1 + (n_sleeve - 1)
    markers = {
        "sleeve_l": [index[(c, r)] for c in (le, le + 1) for r in sleeve_rows],
        "sleeve_r": [index[(c, r)] for c in (re_ - 1, re_) for r in sleeve_rows],
        "hem_l": [index[(c, r)] for c in (0, 1) for r in (0, 1)],
        "hem_r": [index[(c, r)] for c in (nx_body - 2, nx_body - 1) for r in (0, 1)],
    }
    return np.asarray(pts), np.asarray(tris, dtype=np.int64), markers


def tshirt_scene(
    *,
    view_size: float = 0.7,
    body_vertices: tuple[int, int] = (7, 11),
    sleeve_vertices: int = 4,
    mass: float = 0.06,
    radius: float = 0.004,
    stiffness: float = 2e4,
    thickness: float = 0.002,
    damping: float = 0.002,
    friction: float = 0.8,
    table_friction: float = 0.8,
    camera_height: float = 1.0,
    timestep: float = 0.01,
    solver_iterations: int = 60,
    selfcollide: str = "auto",
    marker_faces: str = "both",
) -> SceneSpec:
    """A flat T-shirt (body + two sleeves, one sheet), neck up in the image (world +y), hem
    down, with four colour markers: the triangles touching each sleeve's outer end and each
    hem corner. ``marker_faces="both"`` paints them on both faces; ``"front"`` on the face
    that is up at the start only (like stickers: a marker disappears when its part of the
    shirt is turned over)."""
    xy, elems, marker_v = _tshirt_mesh(view_size, body_vertices[0], body_vertices[1], sleeve_vertices)
    pts = np.column_stack([xy, np.full(len(xy), radius)])
    front = ["shirt_front"] * len(elems)
    back = ["shirt_back"] * len(elems)
    for name, verts in marker_v.items():
        vs = set(verts)
        for e, tri in enumerate(elems):
            if all(int(v) in vs for v in tri):
                front[e] = f"marker_{name}"
                if marker_faces == "both":
                    back[e] = f"marker_{name}"
    body = _flexcomp_xml(
        kind_attrs=_direct_attrs(pts, elems),
        materials_attr=" ".join(front),
        mass=mass,
        radius=radius,
        young=stiffness,
        thickness=thickness,
        damping=damping,
        friction=friction,
        selfcollide=selfcollide,
    )
    mats = ["shirt_front", "shirt_back"] + [f"marker_{k}" for k in marker_v]
    xml = _common_xml(
        body=body,
        materials=mats,
        view_size=view_size,
        camera_height=camera_height,
        table_friction=table_friction,
        timestep=timestep,
        solver_iterations=solver_iterations,
    )
    return SceneSpec(
        xml=xml,
        n_vertices=len(pts),
        elements=elems,
        rest_positions=pts,
        front_material=front,
        back_material=back,
        marker_vertices={k: np.asarray(v) for k, v in marker_v.items()},
        view_size=view_size,
        camera_height=camera_height,
    )
