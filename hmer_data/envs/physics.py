"""Named readers and writers over the MuJoCo model of the warehouse (no task logic here).

Everything the env, the task and the tests read from the simulation goes through these methods,
so no caller indexes ``qpos`` by hand.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from hmer_data.envs import layout as L
from hmer_data.envs import scene
from hmer_data.envs.geometry import quat_of_yaw, yaw_of_quat

GRAVITY = 9.81


class ForkliftPhysics:
    """Owns ``MjModel``/``MjData`` and exposes the forklift, pallet and obstacles by name."""

    def __init__(
        self, layout: L.WarehouseLayout = L.V0_LAYOUT, offscreen: tuple[int, int] = (640, 480), max_obstacles: int = scene.MAX_OBSTACLES
    ):
        self.layout = layout
        self.model = mujoco.MjModel.from_xml_string(scene.build_mjcf(layout, offscreen, max_obstacles))
        self.data = mujoco.MjData(self.model)
        m = self.model
        name = mujoco.mj_name2id
        obj = mujoco.mjtObj
        self._qadr = {j: m.jnt_qposadr[name(m, obj.mjOBJ_JOINT, j)] for j in ("base_x", "base_y", "base_yaw", "lift", "pallet_free")}
        self._vadr = {j: m.jnt_dofadr[name(m, obj.mjOBJ_JOINT, j)] for j in ("base_x", "base_y", "base_yaw", "lift", "pallet_free")}
        self.act = {a: name(m, obj.mjOBJ_ACTUATOR, a) for a in ("drive", "tyre_lateral", "steer", "lift")}
        self.lift_act_adr = m.actuator_actadr[self.act["lift"]]
        self.body_forklift = name(m, obj.mjOBJ_BODY, "forklift")
        self.body_carriage = name(m, obj.mjOBJ_BODY, "carriage")
        self.body_pallet = name(m, obj.mjOBJ_BODY, "pallet")
        self.site_lidar = name(m, obj.mjOBJ_SITE, "lidar")
        self.site_fork_tip = name(m, obj.mjOBJ_SITE, "fork_tip")
        self.eq_clamp = name(m, obj.mjOBJ_EQUALITY, "clamp")
        self.geom_floor = name(m, obj.mjOBJ_GEOM, "floor")
        self.geom_tines = np.array([name(m, obj.mjOBJ_GEOM, g) for g in ("tine_left", "tine_right")])
        self.mocap_obstacles = np.array([m.body_mocapid[name(m, obj.mjOBJ_BODY, f"obstacle_{i}")] for i in range(max_obstacles)])
        self.geom_obstacles = np.array([name(m, obj.mjOBJ_GEOM, f"obstacle_{i}") for i in range(max_obstacles)])
        # Geom classes for fast contact classification.
        self.is_pallet_geom = m.geom_bodyid == self.body_pallet
        self.is_vehicle_geom = np.isin(m.geom_bodyid, [self.body_forklift, self.body_carriage])
        self.is_static_geom = (m.geom_bodyid == 0) & (np.arange(m.ngeom) != self.geom_floor)
        self.is_tine_geom = np.isin(np.arange(m.ngeom), self.geom_tines)
        self.pallet_geoms = np.flatnonzero(self.is_pallet_geom)
        self.vehicle_geoms = np.flatnonzero(self.is_vehicle_geom)
        self._carriage_weight = scene.CARRIAGE_MASS * GRAVITY
        self.vehicle_mass = float(m.body_subtreemass[self.body_forklift])
        self.nominal_pallet_mass = float(m.body_mass[self.body_pallet])
        self.nominal_pallet_inertia = m.body_inertia[self.body_pallet].copy()
        self.warning_total = 0
        self._pallet_contype = m.geom_contype[self.pallet_geoms].copy()
        self._pallet_conaffinity = m.geom_conaffinity[self.pallet_geoms].copy()

    # -- randomised parameters --------------------------------------------------------------
    def set_cargo_mass(self, cargo_kg: float) -> None:
        """Mass of pallet + bale; inertia scales with it (same shape)."""
        total = L.PALLET_OWN_MASS + cargo_kg
        self.model.body_mass[self.body_pallet] = total
        self.model.body_inertia[self.body_pallet] = self.nominal_pallet_inertia * (total / self.nominal_pallet_mass)

    def set_floor_friction(self, mu: float) -> None:
        """Floor friction; the lateral tyre force is bounded by mu * m * g."""
        self.model.geom_friction[self.geom_floor, 0] = mu
        limit = mu * self.vehicle_mass * GRAVITY
        self.model.actuator_forcerange[self.act["tyre_lateral"]] = (-limit, limit)

    # -- readers ----------------------------------------------------------------------------
    def base_pose(self) -> tuple[float, float, float]:
        q = self.data.qpos
        return float(q[self._qadr["base_x"]]), float(q[self._qadr["base_y"]]), float(q[self._qadr["base_yaw"]])

    def base_velocity(self) -> tuple[float, float]:
        """Forward speed along the body x axis [m/s] and yaw rate [rad/s]."""
        v = self.data.qvel
        yaw = self.data.qpos[self._qadr["base_yaw"]]
        xd, yd = v[self._vadr["base_x"]], v[self._vadr["base_y"]]
        return float(math.cos(yaw) * xd + math.sin(yaw) * yd), float(v[self._vadr["base_yaw"]])

    def fork_height(self) -> float:
        return float(self.data.qpos[self._qadr["lift"]])

    def fork_velocity(self) -> float:
        return float(self.data.qvel[self._vadr["lift"]])

    def lift_setpoint(self) -> float:
        """The integrated-velocity actuator's height setpoint [m]."""
        return float(self.data.act[self.lift_act_adr])

    def lift_load_kg(self) -> float:
        """Load on the forks as a hydraulic pressure sensor would see it [kg]."""
        force = float(self.data.actuator_force[self.act["lift"]])
        return max(0.0, (force - self._carriage_weight) / GRAVITY)

    def pallet_pos(self) -> np.ndarray:
        return self.data.xpos[self.body_pallet]

    def pallet_mat(self) -> np.ndarray:
        return self.data.xmat[self.body_pallet].reshape(3, 3)

    def pallet_quat(self) -> np.ndarray:
        return self.data.xquat[self.body_pallet]

    def pallet_pose2d(self) -> tuple[float, float, float]:
        p = self.pallet_pos()
        return float(p[0]), float(p[1]), yaw_of_quat(self.pallet_quat())

    def pallet_tilt(self) -> float:
        """Angle between the pallet's up axis and the world up axis [rad]."""
        return math.acos(max(-1.0, min(1.0, float(self.pallet_mat()[2, 2]))))

    def carriage_pos(self) -> np.ndarray:
        return self.data.xpos[self.body_carriage]

    def carriage_mat(self) -> np.ndarray:
        return self.data.xmat[self.body_carriage].reshape(3, 3)

    def carriage_quat(self) -> np.ndarray:
        return self.data.xquat[self.body_carriage]

    def pallet_in_carriage(self) -> tuple[np.ndarray, np.ndarray]:
        """Pallet position and rotation matrix in the carriage frame."""
        rc = self.carriage_mat()
        p = rc.T @ (self.pallet_pos() - self.carriage_pos())
        return p, rc.T @ self.pallet_mat()

    def clamp_engaged(self) -> bool:
        return bool(self.data.eq_active[self.eq_clamp])

    def obstacle_xy(self) -> np.ndarray:
        return self.data.mocap_pos[self.mocap_obstacles, :2]

    def lidar_origin(self) -> np.ndarray:
        return self.data.site_xpos[self.site_lidar]

    def sim_time(self) -> float:
        return float(self.data.time)

    def contact_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Geom ids of the active contacts (geom1, geom2)."""
        n = self.data.ncon
        c = self.data.contact
        return c.geom1[:n], c.geom2[:n]

    def new_warnings(self) -> int:
        """How many MuJoCo warnings were raised since the last call."""
        total = int(self.data.warning.number.sum())
        fresh, self.warning_total = total - self.warning_total, total
        return fresh

    def is_finite(self) -> bool:
        d = self.data
        # A sum is NaN or inf whenever any term is: one reduction per array instead of a mask.
        return math.isfinite(float(d.qpos.sum()) + float(d.qvel.sum()) + float(d.qacc.sum()))

    # -- writers ----------------------------------------------------------------------------
    def reset(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.warning_total = 0
        self.sync_clamp_contacts()

    def set_base_pose(self, pose: tuple[float, float, float]) -> None:
        q = self.data.qpos
        q[self._qadr["base_x"]], q[self._qadr["base_y"]], q[self._qadr["base_yaw"]] = pose

    def set_fork_height(self, h: float) -> None:
        self.data.qpos[self._qadr["lift"]] = h
        self.data.act[self.lift_act_adr] = h

    def set_pallet_pose(self, pos: np.ndarray, quat: np.ndarray) -> None:
        a = self._qadr["pallet_free"]
        self.data.qpos[a : a + 3] = pos
        self.data.qpos[a + 3 : a + 7] = quat

    def set_pallet_pose2d(self, pose: tuple[float, float, float]) -> None:
        self.set_pallet_pose(np.array([pose[0], pose[1], 0.0]), quat_of_yaw(pose[2]))

    def set_controls(self, v: float, omega: float, h_dot: float) -> None:
        ctrl = self.data.ctrl
        ctrl[self.act["drive"]] = v
        ctrl[self.act["tyre_lateral"]] = 0.0
        ctrl[self.act["steer"]] = omega
        ctrl[self.act["lift"]] = h_dot

    def engage_clamp(self) -> None:
        """Weld the pallet to the carriage at their current relative pose (no snap)."""
        eq = self.model.eq_data[self.eq_clamp]
        p, r = self.pallet_in_carriage()
        # Weld data: anchor (3), relpose = pose of body2 (pallet) in body1 (carriage) (pos 3, quat 4),
        # torque scale. Writing the current relative pose makes activation a no-op for the pallet.
        rel_p = p
        q = np.empty(4)
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(r).reshape(-1))
        eq[0:3] = 0.0
        eq[3:6] = rel_p
        eq[6:10] = q
        eq[10] = 1.0
        self.data.eq_active[self.eq_clamp] = 1
        self.sync_clamp_contacts()

    def release_clamp(self) -> None:
        self.data.eq_active[self.eq_clamp] = 0
        self.sync_clamp_contacts()

    def sync_clamp_contacts(self) -> None:
        """While welded, the load needs no contacts with the vehicle: switch them off (and back on)."""
        m, g = self.model, self.pallet_geoms
        if self.clamp_engaged():
            m.geom_contype[g] = scene.CARRIED
            m.geom_conaffinity[g] = self._pallet_conaffinity & ~scene.VEHICLE
        else:
            m.geom_contype[g] = self._pallet_contype
            m.geom_conaffinity[g] = self._pallet_conaffinity

    def step(self, nstep: int) -> None:
        mujoco.mj_step(self.model, self.data, nstep)

    def forward(self) -> None:
        mujoco.mj_forward(self.model, self.data)

    # -- whole state ------------------------------------------------------------------------
    STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION

    def get_state(self) -> np.ndarray:
        size = mujoco.mj_stateSize(self.model, self.STATE_SPEC)
        out = np.empty(size)
        mujoco.mj_getState(self.model, self.data, out, self.STATE_SPEC)
        return out

    def set_state(self, state: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, np.asarray(state, dtype=np.float64), self.STATE_SPEC)
        self.sync_clamp_contacts()
        mujoco.mj_forward(self.model, self.data)
