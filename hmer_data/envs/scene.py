"""Build the MJCF of the v0 warehouse and forklift.

Collision classes (contype / conaffinity bits) keep the contact search to the pairs that matter:
the pallet touches everything, the vehicle touches static geometry and the pallet, the floor only
touches the pallet. The floor's own conaffinity is 0, so it meets exactly the geoms whose conaffinity
names FLOOR. The pallet stands on the floor on four small feet under its outer stringers (four cheap
sphere-plane contacts instead of twelve box-plane ones: the stringers do not name FLOOR); its deck
and bale meet the floor only if it topples. While the clamp's weld holds the load, its contacts with
the vehicle are switched off (the weld already fixes the relative pose) and it keeps colliding with
the world. Moving obstacles take part in no contact at all: they are moved kinematically and
collisions with them are detected geometrically by the task (no infinite-mass shoves).

Geom groups (for LiDAR filtering and rendering): 0 static world, 1 forklift, 2 moving obstacles,
3 pallet and bale, 4 floor markings.
"""

from __future__ import annotations

import math

from hmer_data.envs import layout as L

FLOOR, STATIC, VEHICLE, PALLET, CARRIED = 1, 2, 4, 8, 16
GROUP_STATIC, GROUP_VEHICLE, GROUP_OBSTACLE, GROUP_PALLET, GROUP_MARKING = 0, 1, 2, 3, 4
MAX_OBSTACLES = 4
FOOT_RADIUS = 0.01  # the pallet's feet: spheres whose bottoms are the stringers' bottoms

# Nominal values written into the model; the env overrides the randomised ones at every reset.
VEHICLE_MASS = 3000.0  # chassis 2700 kg (with counterweight) + carriage 150 + mast 150
CHASSIS_MASS = 2850.0
CARRIAGE_MASS = 150.0
YAW_INERTIA = 3200.0  # about the base origin [kg m^2]


def _box(name: str, pos, half, rgba: str, cls: int, aff: int, group: int, extra: str = "") -> str:
    p = " ".join(f"{v:.4f}" for v in pos)
    s = " ".join(f"{v:.4f}" for v in half)
    return (
        f'<geom name="{name}" type="box" pos="{p}" size="{s}" rgba="{rgba}" contype="{cls}" conaffinity="{aff}" group="{group}" {extra}/>'
    )


def _static_world(layout: L.WarehouseLayout) -> str:
    out = []
    for b in layout.static_boxes():
        rgba = "0.55 0.57 0.6 1" if b.name.startswith("wall") else "0.2 0.35 0.65 1"
        if b.name.startswith("rack_block"):
            rgba = "0.75 0.45 0.15 1"
        if b.name == "dock_station":
            rgba = "0.15 0.6 0.3 1"
        out.append(_box(b.name, b.center, b.half, rgba, STATIC, VEHICLE | PALLET, GROUP_STATIC))
    # Floor markings: slots, pick zone, dock. Visual only.
    mark = 'contype="0" conaffinity="0" group="4"'
    for i, x in enumerate(layout.bay_centers_x):
        y = layout.slot_center_y
        out.append(f'<geom name="slot_mark_{i}" type="box" pos="{x} {y} 0.001" size="0.62 0.72 0.001" rgba="0.95 0.85 0.1 1" {mark}/>')
    cx, cy = layout.pick_zone_center
    hx, hy = layout.pick_zone_half
    out.append(f'<geom name="pick_zone_mark" type="box" pos="{cx} {cy} 0.001" size="{hx} {hy} 0.001" rgba="0.2 0.7 0.9 1" {mark}/>')
    dx, dy, _ = layout.dock_pose
    out.append(f'<geom name="dock_mark" type="box" pos="{dx} {dy} 0.001" size="1.5 0.8 0.001" rgba="0.2 0.8 0.3 1" {mark}/>')
    return "\n    ".join(out)


def _forklift(pose: L.Pose2D) -> str:
    x, y, yaw = pose
    v = f'contype="{VEHICLE}" conaffinity="{STATIC | PALLET}" group="{GROUP_VEHICLE}"'
    visual = f'contype="0" conaffinity="0" group="{GROUP_VEHICLE}"'
    cx0, cx1 = L.CHASSIS_X
    chassis_c = ((cx0 + cx1) / 2, 0.0, 0.65)
    chassis_h = ((cx1 - cx0) / 2, L.CHASSIS_HALF_WIDTH, 0.55)
    tz = L.TINE_HALF_THICK
    tines = "\n".join(
        f'<geom name="tine_{side}" type="box" pos="{L.BACKREST_FACE_X + L.TINE_LENGTH / 2:.4f} {s * L.TINE_Y:.4f} {tz:.4f}" '
        f'size="{L.TINE_LENGTH / 2:.4f} {L.TINE_HALF_WIDTH:.4f} {tz:.4f}" rgba="0.25 0.25 0.28 1" friction="0.6" {v}/>'
        for side, s in (("left", 1), ("right", -1))
    )
    cam_tilt = math.radians(12.0)
    return f"""
    <body name="forklift" pos="{x:.4f} {y:.4f} 0" euler="0 0 {yaw:.6f}">
      <joint name="base_x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="base_y" type="slide" axis="0 1 0" damping="0"/>
      <joint name="base_yaw" type="hinge" axis="0 0 1" damping="0"/>
      <inertial pos="-0.45 0 0.55" mass="{CHASSIS_MASS}" diaginertia="1200 2200 {YAW_INERTIA - CHASSIS_MASS * 0.45**2:.1f}"/>
      {_box("chassis", chassis_c, chassis_h, "0.95 0.7 0.05 1", VEHICLE, STATIC | PALLET, GROUP_VEHICLE)}
      {_box("counterweight", (cx0 + 0.2, 0, 0.75), (0.22, L.CHASSIS_HALF_WIDTH + 0.02, 0.45), "0.2 0.2 0.22 1", VEHICLE, STATIC | PALLET, GROUP_VEHICLE)}
      <geom name="guard_post_l" type="box" pos="0.5 0.5 1.6" size="0.04 0.04 0.45" rgba="0.15 0.15 0.15 1" {v}/>
      <geom name="guard_post_r" type="box" pos="0.5 -0.5 1.6" size="0.04 0.04 0.45" rgba="0.15 0.15 0.15 1" {v}/>
      <geom name="guard_roof" type="box" pos="-0.2 0 2.07" size="0.75 0.55 0.03" rgba="0.15 0.15 0.15 1" {v}/>
      <geom name="mast_l" type="box" pos="0.80 0.36 1.15" size="0.04 0.05 1.1" rgba="0.3 0.3 0.32 1" {v}/>
      <geom name="mast_r" type="box" pos="0.80 -0.36 1.15" size="0.04 0.05 1.1" rgba="0.3 0.3 0.32 1" {v}/>
      <geom name="wheel_fl" type="cylinder" pos="{L.DRIVE_AXLE_X} 0.45 0.3" size="0.3 0.12" euler="1.5708 0 0" rgba="0.05 0.05 0.05 1" {visual}/>
      <geom name="wheel_fr" type="cylinder" pos="{L.DRIVE_AXLE_X} -0.45 0.3" size="0.3 0.12" euler="1.5708 0 0" rgba="0.05 0.05 0.05 1" {visual}/>
      <geom name="wheel_r" type="cylinder" pos="-1.0 0 0.22" size="0.22 0.15" euler="1.5708 0 0" rgba="0.05 0.05 0.05 1" {visual}/>
      <geom name="lidar_head" type="cylinder" pos="{L.LIDAR_POS[0]} 0 {L.LIDAR_POS[2]}" size="0.05 0.04" rgba="0.1 0.1 0.1 1" {visual}/>
      <site name="drive" pos="{L.DRIVE_AXLE_X} 0 0.2" size="0.05"/>
      <site name="lidar" pos="{L.LIDAR_POS[0]} {L.LIDAR_POS[1]} {L.LIDAR_POS[2]}" size="0.03"/>
      <camera name="chase" pos="-6 0 4.0" xyaxes="0 -1 0 0.5 0 0.87" fovy="50"/>
      <body name="carriage" pos="{L.CARRIAGE_X} 0 {L.CARRIAGE_Z0}">
        <joint name="lift" type="slide" axis="0 0 1" range="{L.LIFT_RANGE[0]} {L.LIFT_RANGE[1]}" damping="5e4" limited="true"/>
        <inertial pos="0.2 0 0.3" mass="{CARRIAGE_MASS}" diaginertia="30 30 30"/>
        {_box("backrest", (0.025, 0, 0.55), (0.025, 0.5, 0.5), "0.3 0.3 0.32 1", VEHICLE, STATIC | PALLET, GROUP_VEHICLE)}
        {tines}
        <site name="fork_tip" pos="{L.BACKREST_FACE_X + L.TINE_LENGTH:.4f} 0 {tz:.4f}" size="0.02"/>
        <camera name="fork_cam" pos="0.10 0 0.32" xyaxes="0 -1 0 {math.sin(cam_tilt):.5f} 0 {math.cos(cam_tilt):.5f}" fovy="70"/>
      </body>
    </body>"""


def _pallet(pose: L.Pose2D) -> str:
    x, y, yaw = pose
    p = f'contype="{PALLET}" conaffinity="{FLOOR | STATIC | VEHICLE}" group="{GROUP_PALLET}"'
    above_floor = f'contype="{PALLET}" conaffinity="{STATIC | VEHICLE}" group="{GROUP_PALLET}"'
    hx, hy = L.PALLET_HALF
    z0, z1 = L.PALLET_DECK_Z
    wood = "0.6 0.42 0.22 1"
    stringers = "\n".join(
        f'<geom name="stringer_{i}" type="box" pos="0 {sy} {z0 / 2}" size="{hx} {L.STRINGER_HALF_WIDTH} {z0 / 2}" rgba="{wood}" {above_floor}/>'
        for i, sy in enumerate(L.STRINGER_Y)
    )
    r = FOOT_RADIUS
    feet = "\n".join(
        f'<geom name="foot_{i}" type="sphere" pos="{sx * (hx - r):.4f} {sy * L.STRINGER_Y[2]:.4f} {r}" size="{r}" rgba="{wood}" '
        f'contype="{PALLET}" conaffinity="{FLOOR}" group="{GROUP_PALLET}"/>'
        for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1)))
    )
    bx, by, bz = L.BALE_HALF
    return f"""
    <body name="pallet" pos="{x:.4f} {y:.4f} 0" euler="0 0 {yaw:.6f}">
      <freejoint name="pallet_free"/>
      <inertial pos="0 0 0.45" mass="425" diaginertia="80 95 120"/>
      <geom name="deck" type="box" pos="0 0 {(z0 + z1) / 2}" size="{hx} {hy} {(z1 - z0) / 2}" rgba="{wood}" {p}/>
      {stringers}
      {feet}
      <geom name="bale" type="box" pos="0 0 {z1 + bz}" size="{bx} {by} {bz}" rgba="0.93 0.9 0.8 1" {p}/>
    </body>"""


def _obstacles(n: int) -> str:
    out = []
    for i in range(n):
        out.append(
            f'<body name="obstacle_{i}" mocap="true" pos="0 0 -10">'
            f'<geom name="obstacle_{i}" type="cylinder" size="0.3 0.85" pos="0 0 0.85" rgba="0.85 0.15 0.15 1" '
            f'contype="0" conaffinity="0" group="{GROUP_OBSTACLE}"/></body>'
        )
    return "\n    ".join(out)


def build_mjcf(layout: L.WarehouseLayout = L.V0_LAYOUT, offscreen: tuple[int, int] = (640, 480), max_obstacles: int = MAX_OBSTACLES) -> str:
    """The complete MJCF string.

    The forklift body sits at the world origin so that its planar joints read the world pose
    directly; poses given here are placeholders that every reset overwrites. ``max_obstacles``
    bodies wait for moving obstacles (more only where a perturbation adds obstacles).
    """
    e = layout.half_extent
    w, h = offscreen
    return f"""<mujoco model="hmer_forklift_warehouse_v0">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast" cone="elliptic"/>
  <size nuserdata="{2 * max_obstacles}"/>
  <visual>
    <global offwidth="{w}" offheight="{h}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="floor_tex" type="2d" builtin="checker" rgb1="0.62 0.62 0.6" rgb2="0.56 0.56 0.54" width="256" height="256"/>
    <material name="floor_mat" texture="floor_tex" texrepeat="20 20"/>
  </asset>
  <worldbody>
    <light name="sun" pos="0 0 12" dir="0 0 -1" directional="true" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <camera name="overview" pos="0 -17 17" xyaxes="1 0 0 0 0.7 0.7" fovy="55"/>
    <camera name="top" pos="0 0 26" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <!-- A plane's third size is its render grid: 0.1 m drew 40,000 quads a frame, half of an 84x84 frame's time under llvmpipe. -->
    <geom name="floor" type="plane" size="{e} {e} 1" material="floor_mat" friction="0.8" contype="{FLOOR}" conaffinity="0" group="{GROUP_STATIC}"/>
    {_static_world(layout)}
    {_forklift((0.0, 0.0, 0.0))}
    {_pallet((layout.pick_zone_center[0], layout.pick_zone_center[1], 0.0))}
    {_obstacles(max_obstacles)}
  </worldbody>
  <equality>
    <weld name="clamp" body1="carriage" body2="pallet" active="false" solref="0.01 1"/>
  </equality>
  <actuator>
    <velocity name="drive" site="drive" gear="1 0 0 0 0 0" kv="3e4" forcelimited="true" forcerange="-3000 3000"/>
    <velocity name="tyre_lateral" site="drive" gear="0 1 0 0 0 0" kv="3e5" forcelimited="true" forcerange="-24000 24000"/>
    <velocity name="steer" site="drive" gear="0 0 0 0 0 1" kv="3.2e4" forcelimited="true" forcerange="-4800 4800"/>
    <intvelocity name="lift" joint="lift" kp="2e6" actrange="{L.LIFT_RANGE[0]} {L.LIFT_RANGE[1]}"/>
  </actuator>
</mujoco>
"""
