"""The safety retract goes on past the release threshold by the configured clearance."""

from __future__ import annotations

from control_host.config import ControlConfig
from control_host.gravity import Feedback
from control_host.loop import Retractor
from control_host.rig_io import Measurements
from shared_schema.messages import JointPose
from shared_schema.robot import load_robot

ROBOT = load_robot()
CFG = ControlConfig()
DT = CFG.period_s


def _meas(r_mm: float) -> Measurements:
    return Measurements(joints=JointPose(z_mm=100.0, theta_deg=90.0, r_mm=r_mm, psi_deg=0.0), positions_valid=True,
                        ft=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), ft_age_s=0.001, ahrs_roll_deg=0.0, ahrs_age_s=0.005)


def _fb(force_n: float) -> Feedback:
    return Feedback(force_axial_n=force_n, force_comp_n=force_n, psi_ahrs_deg=0.0, axis_deg=90.0,
                    ft_age_s=0.001, ahrs_age_s=0.005)


def test_retract_continues_by_the_clearance_after_the_force_reads_released() -> None:
    hold = JointPose(z_mm=100.0, theta_deg=90.0, r_mm=30.0, psi_deg=0.0)
    rt = Retractor(CFG, ROBOT, 0.0, hold, r_goal_mm=40.0, open_loop=False)
    t, r, released_at = 0.0, 30.0, None
    for _ in range(500):
        force = max(0.0, 0.676 * (33.0 - r))          # tissue surface at r = 33 mm
        pose, done, timed_out = rt.step(t, DT, _meas(r), _fb(force))
        assert not timed_out
        if released_at is None and force < CFG.force_contact_n:
            released_at = r
        if done:
            break
        r = pose.r_mm                                  # an ideal drive
        t += DT
    assert done and released_at is not None
    assert r >= released_at + CFG.release_clearance_mm - 0.5
    assert r <= released_at + CFG.release_clearance_mm + CFG.retract_speed_mm_s * DT + 1e-9
