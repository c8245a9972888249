"""The safety retract: on past the release threshold by the clearance; open-loop to the stand-off; a timeout."""

from __future__ import annotations

import pytest

from control_host.config import ControlConfig
from control_host.cycle import ControlPhase, RetractFrom
from control_host.gravity import Feedback
from control_host.retract import Retractor
from control_host.rig_io import Measurements
from shared_schema.messages import JointPose
from shared_schema.robot import load_robot

ROBOT = load_robot()
CFG = ControlConfig()
DT = CFG.period_s


def _meas(r_mm: float) -> Measurements:
    return Measurements(joints=JointPose(z_mm=100.0, theta_deg=90.0, r_mm=r_mm, psi_deg=0.0), positions_valid=True,
                        ft=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), ft_age_s=0.001, ahrs_roll_deg=0.0, ahrs_age_s=0.005)


def _fb(force_n: float | None) -> Feedback:
    return Feedback(force_axial_n=force_n, force_comp_n=force_n, psi_ahrs_deg=0.0, axis_deg=90.0,
                    ft_age_s=0.001, ahrs_age_s=0.005)


def test_retract_continues_by_the_clearance_after_the_force_reads_released() -> None:
    hold = JointPose(z_mm=100.0, theta_deg=90.0, r_mm=30.0, psi_deg=0.0)
    rt = Retractor(CFG, ROBOT, 0.0, RetractFrom(hold=hold, r_goal_mm=40.0), open_loop=False)
    t, r, released_at, done = 0.0, 30.0, None, False
    for _ in range(500):
        force = max(0.0, 0.676 * (33.0 - r))          # tissue surface at r = 33 mm
        cmd = rt.step(t, _meas(r), _fb(force))
        assert not cmd.quick_stop and cmd.phase is ControlPhase.RETRACT
        assert (cmd.pose.z_mm, cmd.pose.theta_deg, cmd.pose.psi_deg) == (100.0, 90.0, 0.0)   # only r moves
        if released_at is None and force < CFG.force_contact_n:
            released_at = r
        if cmd.done:
            done = True
            break
        r = cmd.pose.r_mm                              # an ideal drive
        t += DT
    assert done and released_at is not None
    assert r >= released_at + CFG.release_clearance_mm - 0.5
    assert r <= released_at + CFG.release_clearance_mm + CFG.retract_speed_mm_s * DT + 1e-9


def test_open_loop_retract_goes_back_to_the_standoff_and_times_out_into_a_quick_stop() -> None:
    hold = JointPose(z_mm=100.0, theta_deg=90.0, r_mm=30.0, psi_deg=0.0)
    rt = Retractor(CFG, ROBOT, 0.0, RetractFrom(hold=hold, r_goal_mm=40.0), open_loop=True)
    t, r = 0.0, 30.0
    cmd = rt.step(t, _meas(r), _fb(5.0))
    while not cmd.done:
        r = cmd.pose.r_mm
        t += DT
        cmd = rt.step(t, _meas(r), _fb(5.0))           # the force never reads released: open loop ignores it
    assert cmd.pose.r_mm == pytest.approx(40.0, abs=CFG.retract_speed_mm_s * DT)
    # a drive that never follows: after retract_timeout_s the retract asks for a quick stop
    stuck = Retractor(CFG, ROBOT, 0.0, RetractFrom(hold=hold, r_goal_mm=40.0), open_loop=True)
    t = 0.0
    while t <= CFG.retract_timeout_s:
        assert not stuck.step(t, _meas(30.0), _fb(None)).quick_stop
        t += DT
    assert stuck.step(t, _meas(30.0), _fb(None)).quick_stop
