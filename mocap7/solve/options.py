"""The solve's options (one value for every stage, `mocap7.toml` and the
CLI fill it) and the sensor sites the solve needs."""
from __future__ import annotations

from dataclasses import dataclass

REQUIRED_SITES = ("hip", "head", "left_hand", "right_hand", "left_foot", "right_foot")


@dataclass
class SolveOptions:
    calibration: str = "auto"          # auto | marker | START-END (seconds)
    smooth_hz: float | None = 6.0      # None/0: off
    foot_lock: bool = True
    floor: bool = True                 # feet never through the floor
    elbow_swivel: str = "wrist"        # wrist: the most probable wrist; normal: the paper's normal vector
    elbow_prior: float = 2.0           # weight of the learned elbow direction (swivel_prior.py); 0: off
    knee_prior: float = 0.7            # weight of the learned knee direction (swivel_prior.py); 0: off
    knee_foot_share: float = 0.6       # the knee's hinge axis: this share from the foot, the rest from the pelvis
    from_s: float | None = None
    to_s: float | None = None
    fps: float | None = None
    forearm_twist: float = 0.6         # share of the hand's twist the forearm takes
    soft_reach_m: float = 0.008        # the arms' soft reach (ik.soft_reach)
    leg_soft_reach_m: float = 0.004    # the legs'
    max_fill_s: float = 0.5
    workers: int = 0                   # IK processes; 0: as many as the take is worth (parallel.default_workers)
    retarget: str = "pose"             # pose: the actor's joint angles; reach: the hands where the actor's touch
                                       # the body or each other (retarget.py)
