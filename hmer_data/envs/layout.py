"""The v0 warehouse: fixed geometry of walls, racks, slots, dock and pick zone.

Frozen with ``hmer/ForkliftWarehouse-v0``: the rule-based demonstrator is tuned against these
numbers, so any change here is a new env version, never a silent edit. World frame: origin at the
warehouse centre, x east, y north, z up; yaw is CCW from +x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

Pose2D = tuple[float, float, float]  # (x [m], y [m], yaw [rad])


@dataclass(frozen=True)
class Box:
    """An axis-aligned static box: centre and half sizes [m]."""

    name: str
    center: tuple[float, float, float]
    half: tuple[float, float, float]


@dataclass(frozen=True)
class Lane:
    """A straight segment along which one moving obstacle walks back and forth."""

    start: tuple[float, float]
    end: tuple[float, float]

    @property
    def length(self) -> float:
        return math.dist(self.start, self.end)


# Forklift geometry in its base frame (origin on the floor at the chassis centre, x forward).
CHASSIS_X = (-1.35, 0.75)  # rear and front faces [m]
CHASSIS_HALF_WIDTH = 0.55
DRIVE_AXLE_X = 0.40  # the drive site: where v is measured and the lateral tyre force acts
LIDAR_POS = (0.80, 0.0, 0.35)
CARRIAGE_X = 0.85  # carriage origin (backrest back face) along base x
CARRIAGE_Z0 = 0.015  # carriage origin height at fork_height = 0
BACKREST_FACE_X = 0.05  # in the carriage frame
TINE_LENGTH = 1.10
TINE_HALF_WIDTH = 0.06
TINE_HALF_THICK = 0.025
TINE_Y = 0.22  # lateral offset of each tine centre
LIFT_RANGE = (0.0, 1.0)  # fork height [m]

# Pallet (stringer type, no bottom boards) in its own frame: x = fork entry direction,
# origin on the floor below the centre. The forks enter at the -x face.
PALLET_HALF = (0.60, 0.50)  # half depth (x) and half width (y)
PALLET_DECK_Z = (0.10, 0.13)  # deck bottom and top
STRINGER_Y = (0.0, -0.44, 0.44)
STRINGER_HALF_WIDTH = 0.06
BALE_HALF = (0.55, 0.475, 0.40)  # the cotton bale strapped on the deck
PALLET_OWN_MASS = 25.0  # [kg], without the bale

# Seat: where the pallet origin sits in the carriage frame when fully inserted and resting on
# the tines (pallet face against the backrest, deck bottom on the tine tops).
SEAT_IN_CARRIAGE = (BACKREST_FACE_X + PALLET_HALF[0], 0.0, 2 * TINE_HALF_THICK - PALLET_DECK_Z[0])


@dataclass(frozen=True)
class WarehouseLayout:
    """Everything static about the v0 warehouse."""

    half_extent: float = 10.0  # the walls' inner faces at +-10 m: a 20 m x 20 m floor
    wall_height: float = 3.0
    dock_pose: Pose2D = (-7.5, -7.5, 0.0)
    dock_station: Box = Box("dock_station", (-9.6, -7.5, 0.5), (0.3, 0.7, 0.5))
    pick_zone_center: tuple[float, float] = (6.8, -6.0)
    pick_zone_half: tuple[float, float] = (1.3, 1.3)  # floor marking of the zone
    pick_approach: Pose2D = (3.5, -6.0, 0.0)  # where navigation hands over to picking
    # Racks on the north wall: floor bays, pallets go in facing north.
    bay_centers_x: tuple[float, ...] = (-5.6, -4.0, -2.4, -0.8, 0.8, 2.4, 4.0, 5.6)
    bay_width: float = 1.6
    bay_front_y: float = 7.85
    bay_back_y: float = 9.55
    slot_center_y: float = 8.65
    rack_post_half: float = 0.05
    rack_height: float = 2.8
    slot_approach_offset: float = 3.6  # slot approach: base this far south of the slot centre
    # Free-standing rack blocks in the middle: the reason navigation needs a planner.
    rack_blocks: tuple[Box, ...] = (
        Box("rack_block_west", (-3.0, 0.0, 1.2), (2.5, 0.6, 1.2)),
        Box("rack_block_east", (4.0, 1.0, 1.2), (2.0, 0.6, 1.2)),
    )
    lanes: tuple[Lane, ...] = (
        Lane((-6.0, -3.0), (4.0, -3.0)),
        Lane((-7.0, 2.7), (7.0, 2.7)),
        Lane((0.75, -5.0), (0.75, 2.0)),
        Lane((-8.3, -4.5), (-8.3, 6.0)),
        Lane((8.5, -2.5), (8.5, 6.0)),
        Lane((-4.0, -8.8), (3.0, -8.8)),
    )
    extra_boxes: tuple[Box, ...] = field(default_factory=tuple)

    def slot_pose(self, bay: int) -> Pose2D:
        """Target pose of the pallet origin in bay ``bay`` (pallet x axis pointing north)."""
        return (self.bay_centers_x[bay], self.slot_center_y, math.pi / 2)

    def slot_approach(self, bay: int) -> Pose2D:
        """Base pose facing the bay from which placing takes over."""
        return (self.bay_centers_x[bay], self.slot_center_y - self.slot_approach_offset, math.pi / 2)

    @property
    def n_bays(self) -> int:
        return len(self.bay_centers_x)

    def static_boxes(self) -> list[Box]:
        """All static collision boxes: walls, rack posts, rack back panel, rack blocks, dock."""
        e, h = self.half_extent, self.wall_height / 2
        t = 0.1
        boxes = [
            Box("wall_north", (0.0, e + t, h), (e + 2 * t, t, h)),
            Box("wall_south", (0.0, -e - t, h), (e + 2 * t, t, h)),
            Box("wall_east", (e + t, 0.0, h), (t, e, h)),
            Box("wall_west", (-e - t, 0.0, h), (t, e, h)),
            self.dock_station,
            *self.rack_blocks,
            *self.extra_boxes,
        ]
        p = self.rack_post_half
        edges = sorted({round(c + s * self.bay_width / 2, 4) for c in self.bay_centers_x for s in (-1, 1)})
        for i, x in enumerate(edges):
            for j, y in enumerate((self.bay_front_y + p, self.bay_back_y - p)):
                boxes.append(Box(f"rack_post_{i}_{j}", (x, y, self.rack_height / 2), (p, p, self.rack_height / 2)))
        x0, x1 = edges[0], edges[-1]
        # Top beams tie the posts together (high above the mast) and a back panel closes the bays.
        boxes.append(Box("rack_beam_front", ((x0 + x1) / 2, self.bay_front_y + p, self.rack_height - p), ((x1 - x0) / 2, p, p)))
        boxes.append(
            Box(
                "rack_back_panel",
                ((x0 + x1) / 2, self.bay_back_y + 0.02, self.rack_height / 2),
                ((x1 - x0) / 2, 0.02, self.rack_height / 2),
            )
        )
        return boxes


V0_LAYOUT = WarehouseLayout()
