"""The ``robot`` section: geometry, masses and workspace of a rail-and-arm parallel robot."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arrowd.config.reader import Section

ARM_KINDS = ("simple", "parallelogram")


@dataclass(frozen=True)
class ChainConfig:
    """One actuator: a carriage on a rail parallel to x and a fixed-length arm to the platform."""

    rail: str
    rail_y_m: float
    rail_z_m: float
    arm: str                 #: "simple" or "parallelogram"
    length_m: float
    attach_m: np.ndarray     #: (3,) attachment point b_i in the platform frame
    branch: int              #: s_i = +1: carriage behind its attachment point (q_i < B_ix)


@dataclass(frozen=True)
class WorkspaceConfig:
    x_m: tuple[float, float]
    y_m: tuple[float, float]
    z_m: tuple[float, float]
    theta_rad: tuple[float, float]
    max_condition: float


@dataclass(frozen=True)
class MassConfig:
    carriage_kg: float
    platform_kg: float
    platform_inertia_kg_m2: float
    simple_arm_kg: float
    parallelogram_kg: float


@dataclass(frozen=True)
class RobotConfig:
    kinematics: str
    gravity_m_s2: float
    home_pose: np.ndarray            #: (4,) X0
    chains: tuple[ChainConfig, ...]
    rail_travel_m: tuple[float, float]
    carriage_length_m: float
    carriage_min_gap_m: float
    masses: MassConfig
    workspace: WorkspaceConfig
    #: (n,) true carriage positions where each home switch (0x60FD bit 2) rises, moving +x
    home_switch_m: np.ndarray

    @property
    def n_joints(self) -> int:
        return len(self.chains)


def parse_robot(sec: Section) -> RobotConfig:
    kinematics = sec.str("kinematics", choices=("rail_arms",))
    gravity = sec.float("gravity_m_s2", above=0.0)
    home = sec.vector("home_pose", 4)
    rails_sec = sec.section("rails")
    rails = {}
    for name in rails_sec.keys():
        r = rails_sec.section(name)
        rails[name] = (r.float("y_m"), r.float("z_m"))
        r.check_unused()
    rails_sec.check_unused()
    if not rails:
        raise rails_sec.error(None, "expected at least one rail")
    chains = []
    for ch in sec.sections("chains", min_len=1):
        rail = ch.str("rail", choices=sorted(rails))
        branch = ch.int("branch")
        if branch not in (-1, 1):
            raise ch.error("branch", f"must be +1 or -1, got {branch}")
        chains.append(ChainConfig(
            rail=rail, rail_y_m=rails[rail][0], rail_z_m=rails[rail][1],
            arm=ch.str("arm", choices=ARM_KINDS),
            length_m=ch.float("length_m", above=0.0),
            attach_m=ch.vector("attach_m", 3),
            branch=branch,
        ))
        ch.check_unused()
    if len(chains) < 4:
        raise sec.error("chains", f"a 4-DOF platform needs at least 4 chains, got {len(chains)}")
    travel = sec.range("rail_travel_m")
    carriage_len = sec.float("carriage_length_m", above=0.0)
    gap = sec.float("carriage_min_gap_m", above=0.0)
    if gap < carriage_len:
        raise sec.error("carriage_min_gap_m",
                        f"must be at least carriage_length_m ({carriage_len}), got {gap}")
    m = sec.section("masses")
    masses = MassConfig(
        carriage_kg=m.float("carriage_kg", above=0.0),
        platform_kg=m.float("platform_kg", above=0.0),
        platform_inertia_kg_m2=m.float("platform_inertia_kg_m2", above=0.0),
        simple_arm_kg=m.float("simple_arm_kg", minval=0.0),
        parallelogram_kg=m.float("parallelogram_kg", minval=0.0),
    )
    m.check_unused()
    w = sec.section("workspace")
    th = w.range("theta_deg")
    workspace = WorkspaceConfig(
        x_m=w.range("x_m"), y_m=w.range("y_m"), z_m=w.range("z_m"),
        theta_rad=(float(np.radians(th[0])), float(np.radians(th[1]))),
        max_condition=w.float("max_condition", above=1.0),
    )
    w.check_unused()
    home_switch_m = sec.vector("home_switch_m", len(chains), minval=travel[0], maxval=travel[1])
    sec.check_unused()
    return RobotConfig(home_switch_m=home_switch_m, kinematics=kinematics, gravity_m_s2=gravity, home_pose=home,
                       chains=tuple(chains), rail_travel_m=travel, carriage_length_m=carriage_len,
                       carriage_min_gap_m=gap, masses=masses, workspace=workspace)
