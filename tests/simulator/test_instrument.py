"""SimInstrument on the analytic stand-in gear: samples, truth, seeding, alarms, faults, abort."""

import math
import threading
import time

import numpy as np
import pytest
from sim_standin import nearest_on, standin_gear

from toothscan.drivers.instrument import Identity, Status
from toothscan.geometry.errors import BadInput
from toothscan.simulator.faults import FaultConfig
from toothscan.simulator.instrument import (
    ALARM_COLLISION,
    ALARM_NO_CONTACT,
    ALARM_NOT_HOMED,
    ALARM_OVERTRAVEL,
    ALARM_STUCK,
    STUCK_REPEATS,
    SimAborted,
    SimAlarm,
    SimInstrument,
    Timing,
)
from toothscan.simulator.truth import rotation_z

FLANKS = standin_gear()
FAST = Timing(accel=None)


def make(seed=0, noise_um=0.0, faults=None, timing=FAST, scenario="pitted", radius=1.0):
    inst = SimInstrument(None, scenario, seed=seed, noise_um=noise_um, probe_radius=radius,
                         faults=faults, timing=timing, flanks=FLANKS)
    inst.home()
    return inst


def line(side="convex", tooth=0, n=31, face=0.0, radius=1.0, offset=0.0):
    """Probe-centre targets along the profile of one flank of one tooth, and their normals."""
    f, p = np.full(n, face), np.linspace(-0.95, 0.95, n)
    P, N = FLANKS[side].evaluate(f, p)
    turn = rotation_z(np.asarray(2 * np.pi * tooth / 37))
    return (P + (radius + offset) * N) @ turn.T, N @ turn.T


def scan(inst, line_id, c0, a):
    out = list(inst.scan_samples(line_id, c0, a))
    return (np.array([s for s, _, _ in out]), np.array([i for _, i, _ in out]),
            np.array([x for _, _, x in out]).reshape(-1, 3))


def test_identity_and_status():
    inst = SimInstrument(None, "new", seed=12, flanks=FLANKS, timing=FAST)
    ident = inst.identify()
    assert isinstance(ident, Identity) and ident.serial_number == "SIM-000012"
    st = inst.status()
    assert isinstance(st, Status) and st.state == "idle" and not st.homed
    inst.home()
    assert inst.status().homed
    inst.set_probe(2.5)
    assert inst.status().probe_radius == 2.5 and inst.identify().probe_radius == 2.5
    for bad in (0.0, -1.0, float("nan"), 50.0):
        with pytest.raises(BadInput):
            inst.set_probe(bad)


def test_scan_before_home_raises_not_homed():
    inst = SimInstrument(None, "new", flanks=FLANKS, timing=FAST)
    c0, a = line()
    with pytest.raises(SimAlarm) as err:
        list(inst.scan_samples(0, c0, a))
    assert err.value.code == ALARM_NOT_HOMED
    assert inst.status().state == "alarm" and inst.status().alarm_code == ALARM_NOT_HOMED
    inst.home()
    assert inst.status().state == "idle" and inst.status().alarm_code == 0


@pytest.mark.parametrize("side, tooth", [("convex", 0), ("concave", 0), ("convex", 5),
                                         ("concave", 36), ("convex", 18)])
def test_noise_free_samples_touch_the_right_true_flank(side, tooth):
    inst = make()
    c0, a = line(side, tooth, offset=0.2)
    seq, idx, xyz = scan(inst, 7, c0, a)
    assert np.array_equal(idx, np.arange(31))
    assert np.array_equal(seq, np.arange(31))
    back = xyz @ rotation_z(np.asarray(2 * np.pi * tooth / 37))
    for i in range(0, 31, 6):
        dist, _, fp = nearest_on(inst.true[side], back[i])
        assert abs(dist - 1.0) < 1e-6
        assert abs(fp[0]) < 0.05
    other = "concave" if side == "convex" else "convex"
    dist_other, _, _ = nearest_on(inst.true[other], back[15])
    assert abs(dist_other - 1.0) > 0.5
    assert np.abs(np.cross(xyz - c0, a)).max() < 1e-9


def test_record_holds_what_was_sent_and_seq_runs_across_lines():
    inst = make(noise_um=0.3)
    c0, a = line()
    s1, i1, x1 = scan(inst, 3, c0, a)
    s2, i2, x2 = scan(inst, 4, *line(face=0.5))
    assert np.array_equal(np.r_[s1, s2], np.arange(62))
    seq, point_xyz = inst.probe_sample(c0[10], a[10])
    assert seq == 62 and point_xyz.shape == (3,)
    assert len(inst.record) == 63
    assert [r[1] for r in inst.record] == [3] * 31 + [4] * 31 + [-1]
    record = list(inst.record)
    assert [r[2] for r in record[:31]] == list(range(31))
    assert np.array_equal(np.array([r[3] for r in record[31:62]]), x2)
    assert np.array_equal(inst.record[-1][3], point_xyz)
    assert inst.status().position == tuple(point_xyz)


def test_noise_has_the_set_sigma():
    quiet, noisy = make(noise_um=0.0), make(noise_um=0.3)
    c0, a = line(n=200)
    res = np.concatenate([scan(noisy, k, c0, a)[2] - scan(quiet, k, c0, a)[2] for k in range(3)])
    assert res.std() == pytest.approx(0.3e-3, rel=0.08)
    assert abs(res.mean()) < 0.05e-3


def test_seeded_runs_repeat_bit_for_bit_and_rescans_get_new_noise():
    c0, a = line()
    runs = []
    for _ in range(2):
        inst = make(seed=9, noise_um=0.3)
        runs.append([scan(inst, 1, c0, a)[2], scan(inst, 1, c0, a)[2], scan(inst, 2, c0, a)[2]])
    for x, y in zip(runs[0], runs[1], strict=True):
        assert np.array_equal(x, y)
    first, rescan, other = runs[0]
    assert not np.array_equal(first, rescan) and not np.array_equal(first, other)
    assert np.abs(first - rescan).max() < 5e-3
    assert not np.array_equal(scan(make(seed=10, noise_um=0.3), 1, c0, a)[2], first)


def test_overtravel_is_raised_before_motion():
    inst = make()
    c0, a = line()
    c0[20] = (500.0, 0.0, 0.0)
    out = []
    with pytest.raises(SimAlarm) as err:
        out.extend(inst.scan_samples(0, c0, a))
    assert err.value.code == ALARM_OVERTRAVEL and "target 20" in err.value.text
    assert out == [] and len(inst.record) == 0
    assert inst.status().alarm_code == ALARM_OVERTRAVEL
    scan(inst, 0, *line())
    assert inst.status().state == "idle" and inst.status().alarm_code == 0


@pytest.mark.parametrize("offset, code", [(-2.5, ALARM_COLLISION), (2.5, ALARM_NO_CONTACT)])
def test_collision_and_no_contact_stop_at_the_target(offset, code):
    inst = make()
    c0, a = line()
    bad_c0, _ = line(offset=offset)
    c0[12] = bad_c0[12]
    out = []
    with pytest.raises(SimAlarm) as err:
        out.extend(inst.scan_samples(0, c0, a))
    assert err.value.code == code and "target 12" in err.value.text
    assert [i for _, i, _ in out] == list(range(12))


def test_target_near_no_flank_is_no_contact():
    inst = make()
    with pytest.raises(SimAlarm) as err:
        inst.probe_sample(np.array([60.0, 40.0, 0.0]), np.array([1.0, 0.0, 0.0]))
    assert err.value.code == ALARM_NO_CONTACT


def test_injected_alarms_fire_at_their_rate():
    rate, lines, m = 0.01, 60, 31
    inst = make(faults=FaultConfig({"alarm": rate}, seed=2), scenario="new")
    c0, a = line(n=m)
    raised, codes = 0, set()
    for k in range(lines):
        try:
            scan(inst, k, c0, a)
        except SimAlarm as err:
            raised += 1
            codes.add(err.code)
            assert "(injected)" in err.text
    drawn = inst.faults.drawn["alarm"]
    assert raised == inst.faults.fired["alarm"]
    assert abs(raised - drawn * rate) < 5 * math.sqrt(drawn * rate * (1 - rate))
    assert codes == {ALARM_OVERTRAVEL, ALARM_COLLISION}
    assert drawn >= lines * m * 0.5


def test_stuck_probe_repeats_a_point_then_alarms():
    inst = make(faults=FaultConfig({"stuck": 1.0}), noise_um=0.3)
    c0, a = line()
    out = []
    with pytest.raises(SimAlarm) as err:
        out.extend(inst.scan_samples(0, c0, a))
    assert err.value.code == ALARM_STUCK
    assert [i for _, i, _ in out] == list(range(STUCK_REPEATS))
    assert all(np.array_equal(x, out[0][2]) for _, _, x in out)
    with pytest.raises(SimAlarm) as err:
        inst.probe_sample(c0[0], a[0])
    assert err.value.code == ALARM_STUCK


def test_stuck_fires_at_its_rate():
    rate = 0.02
    inst = make(faults=FaultConfig({"stuck": rate}, seed=5), scenario="new")
    c0, a = line()
    raised = 0
    for k in range(40):
        try:
            scan(inst, k, c0, a)
        except SimAlarm as err:
            assert err.code == ALARM_STUCK
            raised += 1
    drawn = inst.faults.drawn["stuck"]
    assert raised == inst.faults.fired["stuck"] > 0
    assert abs(raised - drawn * rate) < 5 * math.sqrt(drawn * rate * (1 - rate))


def test_abort_stops_a_scan_from_another_thread():
    timing = Timing(axis_speed=1000.0, scan_speed=1.0, sample_rate=100.0, accel=1.0)
    inst = make(timing=timing)
    c0, a = line(n=200)
    got = []
    threading.Timer(0.15, inst.abort).start()
    t0 = time.monotonic()
    with pytest.raises(SimAborted):
        for sample in inst.scan_samples(0, c0, a):
            got.append(sample)
    elapsed = time.monotonic() - t0
    assert 0.1 < elapsed < 0.6
    assert 0 < len(got) < 200
    assert inst.status().state == "idle"


def test_timing_paces_scans_by_the_accel_factor():
    timing = Timing(axis_speed=1e6, scan_speed=4.0, sample_rate=1000.0, accel=20.0)
    inst = make(timing=timing)
    c0, a = line(n=31)
    machine_s = np.linalg.norm(np.diff(c0, axis=0), axis=1).sum() / 4.0
    t0 = time.monotonic()
    scan(inst, 0, c0, a)
    elapsed = time.monotonic() - t0
    assert machine_s / 20 * 0.9 < elapsed < machine_s / 20 * 1.5 + 0.05
    assert Timing(accel=None).real(5.0) == 0.0 and Timing(accel=0).real(5.0) == 0.0
    assert Timing(accel=2.0).real(1.0) == 0.5


def test_bad_input_is_rejected():
    inst = make()
    with pytest.raises(BadInput):
        list(inst.scan_samples(0, np.zeros((3, 2)), np.zeros((3, 2))))
    with pytest.raises(BadInput):
        list(inst.scan_samples(0, np.ones((3, 3)), np.zeros((3, 3))))
    with pytest.raises(BadInput):
        Timing(scan_speed=0.0)
    with pytest.raises(BadInput):
        SimInstrument(None, "severe", seed=-1, flanks=FLANKS)
    with pytest.raises(BadInput):
        SimInstrument(None, "rusty", flanks=FLANKS)


def test_probe_radius_sets_the_contact_distance():
    inst = make(radius=2.0)
    c0, a = line(radius=2.0)
    _, xyz = inst.probe_sample(c0[15], a[15])
    dist, _, _ = nearest_on(inst.true["convex"], xyz)
    assert abs(dist - 2.0) < 1e-6


# -- on the real nominal flank of the example design ----------------------------------------

@pytest.fixture(scope="module")
def real(hypoid):
    inst = SimInstrument(hypoid, "pitted", seed=4, noise_um=0.0, timing=FAST)
    inst.home()
    return inst


@pytest.mark.parametrize("side, tooth", [("concave", 0), ("convex", 3), ("concave", 36)])
def test_real_flank_scan_is_exact_and_on_the_right_tooth(real, side, tooth):
    f, p = (x.ravel() for x in np.meshgrid(np.linspace(-1, 1, 5), np.linspace(-1, 1, 31),
                                           indexing="ij"))
    nominal = real.true[side].nominal
    P, N = nominal.evaluate(f, p)
    turn = rotation_z(np.asarray(2 * np.pi * tooth / real.teeth))
    c0, a = (P + N) @ turn.T, N @ turn.T
    seq, idx, xyz = scan(real, 100 + tooth, c0, a)
    assert np.array_equal(idx, np.arange(len(f)))
    assert np.all(np.diff(seq) == 1)
    back = xyz @ turn
    for i in range(0, len(f), 16):
        dist, foot, _ = nearest_on(real.true[side], back[i])
        assert abs(dist - 1.0) < 1e-6
    q = real.truth.point(f, p, side=side, tooth=tooth)
    assert np.abs(np.linalg.norm(xyz - q, axis=1) - 1.0).max() < 1e-3
    depth = real.truth.depth(f, p, side=side)
    moved = np.einsum("ij,ij->i", xyz - c0, a)
    err = np.abs(moved - real.truth.deviation(f, p, side=side))
    assert np.median(err) < 2e-6 and err.max() < 1e-3
    assert depth.min() < -10e-3


def test_real_flank_travel_box_holds_the_member(real):
    lo, hi = real.travel
    for side in ("concave", "convex"):
        P, _ = real.true[side].nominal.evaluate(np.array([-1.0, 1.0]), np.array([-1.0, 1.0]))
        assert np.all(P > lo + 19.0) and np.all(P < hi - 19.0)
    assert real.teeth == 37


def test_faulty_runs_repeat_bit_for_bit():
    def run():
        inst = make(seed=3, noise_um=0.3, faults=FaultConfig.parse("alarm=0.02,stuck=0.02",
                                                                   seed=8))
        c0, a = line()
        events = []
        for k in range(25):
            try:
                scan(inst, k % 5, c0, a)
                events.append(0)
            except SimAlarm as err:
                events.append(err.code)
        return events, inst.record

    (ev1, rec1), (ev2, rec2) = run(), run()
    assert ev1 == ev2 and set(ev1) - {0}
    assert len(rec1) == len(rec2)
    assert all(r1[:3] == r2[:3] and np.array_equal(r1[3], r2[3])
               for r1, r2 in zip(rec1, rec2, strict=True))


def test_status_during_a_scan():
    inst = make()
    scanning = inst.scan_samples(0, *line())
    next(scanning)
    assert inst.status().state == "scanning"
    scanning.close()
    assert inst.status().state == "idle"
