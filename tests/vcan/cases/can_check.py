"""Checks of the CAN rig cases (05-09, 14-16) on a candump -L capture and the reports of
can_closed_loop (loop.json) and exo-rig-sim (sim.json). Python stdlib only.

    can_check.py bring-up    DIR HB_MS CONSUMER_MS
    can_check.py closed-loop DIR PERIOD_S [vm|native]
    can_check.py faults      DIR EXPECTED...      (e.g. "DriveFault { joint: 0, code: 8976 }")
    can_check.py bus-off     DIR
    can_check.py python-drive DIR
    can_check.py lossy       DIR PERIOD_S [vm|native]   (case 14: ~5 % of TPDOs lost, no fault)
    can_check.py error-counters DIR TX RX              (case 15: warning counted, passive latched)
    can_check.py spoof       DIR                       (case 16: a second producer of 0x201)

DIR holds bus.log, loop.json and (except python-drive) sim.json. Prints what it measured as
JSON lines starting with "measured:"; exits 1 with the reasons on the first failed check.

The expected bring-up is written out here byte by byte from the wire contract (docs/can.md),
independently of the Rust codec that produces it.
"""

import json
import sys

ERR_FLAG = 0x20000000
EFF_FLAG = 0x80000000


class Frame:
    __slots__ = ("t", "id", "data", "text")

    def __init__(self, t, can_id, data, text):
        self.t, self.id, self.data, self.text = t, can_id, data, text

    def __repr__(self):
        return f"{self.t / 1e9:.6f} {self.text}"


def parse(path):
    frames = []
    with open(path) as f:
        for line in f:
            parts = line.split()
            if len(parts) < 3:
                continue
            sec, usec = parts[0].strip("()").split(".")
            t = int(sec) * 1_000_000_000 + int(usec) * 1000
            ident, _, data = parts[2].partition("#")
            can_id = int(ident, 16)
            if len(ident) == 8 and not can_id & ERR_FLAG:
                can_id |= EFF_FLAG
            payload = bytes.fromhex(data) if data and data != "R" else b""
            frames.append(Frame(t, can_id, payload, parts[2]))
    # vcan hands frames to the receivers through per-CPU backlogs: a recorder may read two
    # frames sent from different CPUs in the opposite order. The kernel timestamps are the bus
    # order (a stable sort keeps the file's order where they tie).
    frames.sort(key=lambda f: f.t)
    return frames


def load(path):
    with open(path) as f:
        return json.load(f)


FAILED = []


def check(ok, what):
    if not ok:
        FAILED.append(what)
        print(f"FAIL: {what}")
    return ok


def measured(**kv):
    print("measured: " + json.dumps(kv, sort_keys=True))


def finish():
    if FAILED:
        print(f"{len(FAILED)} check(s) failed")
        sys.exit(1)
    print("all checks passed")


def rpdo(f):
    """(controlword, torque) of a drive RPDO1 (node 1), else None."""
    if f.id != 0x201 or len(f.data) != 4:
        return None
    return int.from_bytes(f.data[0:2], "little"), int.from_bytes(f.data[2:4], "little", signed=True)


def safe(r):
    cw, torque = r
    return torque == 0 and cw & 0x0F != 0x0F


def statusword(f):
    if f.id == 0x181 and len(f.data) == 6:
        return int.from_bytes(f.data[0:2], "little")
    return None


def operation_enabled(sw):
    return sw is not None and sw & 0x6F == 0x27


def expected_bring_up(hb_ms, consumer_ms):
    hb = f"{hb_ms & 0xFF:02X}{hb_ms >> 8:02X}"
    cons = f"{consumer_ms & 0xFF:02X}{consumer_ms >> 8:02X}7F00"
    return [
        "000#8201", "000#8202",
        # drive: Disable voltage, target torque 0, rated torque?
        "601#2B40600000000000", "601#2B71600000000000", "601#4076600000000000",
        # the drive's own limits, each read back: max torque 1000 per mille (the rated torque, no
        # max_torque_nm here), abort connection option 3 (quick stop), quick stop option 2
        # (quick-stop ramp, then Switch on disabled), fault reaction option 0 (disable at once)
        "601#2B726000E8030000", "601#4072600000000000", "601#2B07600003000000", "601#4007600000000000",
        "601#2B5A600002000000", "601#405A600000000000", "601#2B5E600000000000", "601#405E600000000000",
        # mode 10, mode display?
        "601#2F6060000A000000", "601#4061600000000000",
        # RPDO1 0x201: controlword 0x6040, target torque 0x6071; event-driven (255)
        "601#2300140101020080", "601#2F001402FF000000", "601#2F00160000000000",
        "601#2300160110004060", "601#2300160210007160", "601#2F00160002000000",
        "601#2300140101020000",
        # TPDO1 0x181: statusword 0x6041, position 0x6064; every SYNC (1); no RTR
        "601#23001801810100C0", "601#2F00180201000000", "601#2F001A0000000000",
        "601#23001A0110004160", "601#23001A0220006460", "601#2F001A0002000000",
        "601#2300180181010040",
        # TPDO2 0x281: velocity 0x606C, torque actual 0x6077
        "601#23011801810200C0", "601#2F01180201000000", "601#2F011A0000000000",
        "601#23011A0120006C60", "601#23011A0210007760", "601#2F011A0002000000",
        "601#2301180181020040",
        # heartbeat producer; heartbeat consumer of node 0x7F
        f"601#2B171000{hb}0000", f"601#23161001{cons}",
        # encoder TPDO1 0x182: position value 0x6004
        "602#23001801820100C0", "602#2F00180201000000", "602#2F001A0000000000",
        "602#23001A0120000460", "602#2F001A0001000000", "602#2300180182010040",
        f"602#2B171000{hb}0000",
        # theta's zero: position actual, joint encoder position
        "601#4064600000000000", "602#4004600000000000",
        "000#0101", "000#0102",
    ]


SHUTDOWN_NMT = ["000#8001", "000#8002"]  # Enter pre-operational, after the last Disable voltage


def cmd_bring_up(d, hb_ms, consumer_ms):
    frames = parse(f"{d}/bus.log")
    want = expected_bring_up(int(hb_ms), int(consumer_ms))
    master = [f for f in frames if f.id in (0x000, 0x601, 0x602)]
    check([f.text for f in master[-2:]] == SHUTDOWN_NMT, f"the run ends without {SHUTDOWN_NMT}: {master[-2:]}")
    master = master[:-2]
    got = [f.text for f in master[: len(want)]]
    for i, (g, w) in enumerate(zip(got, want)):
        if not check(g == w, f"bring-up frame {i}: got {g}, want {w}"):
            break
    check(len(got) == len(want), f"{len(got)} of {len(want)} bring-up frames")
    check(len(master) == len(want), f"{len(master) - len(want)} extra NMT/SDO frames (retries?)")
    # every request answered, in order, without abort
    idx = {id(f): i for i, f in enumerate(frames)}
    for f in master:
        if f.id == 0x000:
            continue
        later = [g for g in frames[idx[id(f)] + 1:] if g.id == f.id - 0x80]
        if not check(later, f"no answer to {f.text}"):
            continue
        a = later[0]
        check(a.data[0] != 0x80, f"{f.text} aborted: {a.text}")
        check(a.data[1:4] == f.data[1:4], f"{f.text} answered for another object: {a.text}")
        check((a.data[0] == 0x60) == (f.data[0] >> 5 == 1), f"{f.text}: wrong kind of answer {a.text}")
    # boot-ups after the resets and before the first SDO request
    t_reset = master[1].t if len(master) > 1 else 0
    t_sdo = master[2].t if len(master) > 2 else 0
    for node in (1, 2):
        boot = [f for f in frames if f.id == 0x700 + node and f.data == b"\x00" and t_reset <= f.t <= t_sdo]
        check(boot, f"no boot-up of node {node} between the reset and the first SDO")
    t_start = master[-1].t if master else 0
    for node in (1, 2):
        check(any(f.id == 0x700 + node and f.data == b"\x05" and f.t >= t_start for f in frames),
              f"node {node} never reported Operational")
    # after the start: nothing enables, one RPDO1 per SYNC, all zero
    after = [f for f in frames if f.t >= t_start]
    syncs = [f for f in after if f.id == 0x080]
    rpdos = [rpdo(f) for f in after if rpdo(f)]
    check(len(syncs) >= 100, f"only {len(syncs)} SYNCs after the start")
    check(all(r == (0, 0) for r in rpdos), f"non-zero RPDO1 while never enabled: {set(rpdos)}")
    check(not any(operation_enabled(statusword(f)) for f in frames), "the drive reported Operation enabled")
    sws = sorted({statusword(f) for f in after if statusword(f) is not None})
    check(sws == [0x0250], f"statuswords after the start: {[hex(s) for s in sws]} (want only 0x0250)")
    between = per_sync(after)
    bad = [k for k, ids in enumerate(between[:-1]) if ids.count(0x201) != 1]
    check(not bad, f"{len(bad)} SYNC periods without exactly one RPDO1 (first: {bad[:5]})")
    hbs = [f.t for f in frames if f.id == 0x77F]
    gaps = [(b - a) / 1e6 for a, b in zip(hbs, hbs[1:])]
    sim = load(f"{d}/sim.json")
    check(sim["sdo_aborts"] == 0, f"{sim['sdo_aborts']} SDO aborts")
    check(sim["joints"][0]["enable_entries"] == 0, "the drive entered Operation enabled")
    loop = load(f"{d}/loop.json")
    measured(bring_up_s=loop.get("bring_up_s"), bring_up_frames=len(want), syncs_after_start=len(syncs),
             master_heartbeat_ms_min=min(gaps) if gaps else None, master_heartbeat_ms_max=max(gaps) if gaps else None)
    finish()


def frames_per_sync(frames):
    """The frames between consecutive SYNCs (the frames before the first SYNC dropped)."""
    out = []
    for f in frames:
        if f.id == 0x080:
            out.append([])
        elif out:
            out[-1].append(f)
    return out


def per_sync(frames):
    """The ids between consecutive SYNCs."""
    return [[f.id for f in group] for group in frames_per_sync(frames)]


def rpdo_after_tpdos(ids):
    """One SYNC period's ids: the drive's RPDO1 went out after this cycle's three TPDOs."""
    return 0x201 in ids and all(x in ids[: ids.index(0x201)] for x in (0x181, 0x281, 0x182))


def ran_clean(loop):
    """can_closed_loop brought the rig up, enabled it and raised no fault."""
    check(loop.get("bring_up_error") is None, f"bring-up failed: {loop.get('bring_up_error')}")
    check(loop["faults"] == [], f"faults: {loop['faults']}")
    check(loop["enabled_at_cycle"] is not None, "never enabled")


def run_commands(cmds, doc):
    """`PROG CHECK ARGS...`: runs cmds[CHECK](*ARGS), or prints `doc` and exits 2."""
    if len(sys.argv) < 3 or sys.argv[1] not in cmds:
        print(doc)
        sys.exit(2)
    cmds[sys.argv[1]](*sys.argv[2:])


def interval_stats(ts, period_s):
    d = sorted((b - a) / 1000.0 for a, b in zip(ts, ts[1:]))
    if not d:
        return {}
    p = period_s * 1e6
    jit = sorted(abs(x - p) for x in d)
    q = lambda v, f: v[min(len(v) - 1, int(round((len(v) - 1) * f)))]  # noqa: E731
    return {"n": len(d), "mean_us": round(sum(d) / len(d), 1), "min_us": round(d[0], 1), "max_us": round(d[-1], 1),
            "jitter_p50_us": round(q(jit, 0.5), 1), "jitter_p99_us": round(q(jit, 0.99), 1),
            "jitter_max_us": round(jit[-1], 1)}


def cmd_closed_loop(d, period_s, mode="native"):
    """Natively the TPDOs must be in by the deadline (nearly) always; under QEMU/TCG, which is
    no real-time platform, the timing is measured and only loosely bounded."""
    period_s = float(period_s)
    vm = mode == "vm"
    frames = parse(f"{d}/bus.log")
    loop = load(f"{d}/loop.json")
    sim = load(f"{d}/sim.json")
    ran_clean(loop)
    rms = loop["rms_error_deg"]
    check(rms is not None and rms < 1.0, f"RMS tracking error {rms}° (want < 1°)")
    check(loop["cycles_without_exactly_one_rpdo"] == 0, f"{loop['cycles_without_exactly_one_rpdo']} cycles without exactly one RPDO1 (rig side)")
    t_start = max(f.t for f in frames if f.text in ("000#0101", "000#0102"))
    after = [f for f in frames if f.t >= t_start]
    syncs = [f.t for f in after if f.id == 0x080]
    between = per_sync(after)[:-1]
    one = sum(1 for ids in between if ids.count(0x201) == 1)
    check(one == len(between), f"{len(between) - one} of {len(between)} SYNC periods without exactly one RPDO1 (capture)")
    in_order = sum(1 for ids in between if rpdo_after_tpdos(ids))
    need = 0.85 if vm else 0.99
    check(in_order >= need * len(between), f"RPDO1 after this cycle's three TPDOs in only {in_order} of {len(between)} periods (need {need:.0%})")
    missing = loop["stats"]["missing_pdos"]
    allowed = (0.10 if vm else 0.01) * 3 * loop["cycles"]
    check(missing <= allowed, f"{missing} missing TPDOs of {3 * loop['cycles']} (allowed {allowed:.0f})")
    check(sim["joints"][0]["torque_while_disabled"] == 0, "torque applied outside Operation enabled")
    check(sim["joints"][0]["enable_entries"] == 1, f"enable entries {sim['joints'][0]['enable_entries']}")
    # RPDO1 latency after its SYNC (the loop's compute time included)
    lat = []
    t_sync = None
    for f in after:
        if f.id == 0x080:
            t_sync = f.t
        elif f.id == 0x201 and t_sync is not None:
            lat.append((f.t - t_sync) / 1000.0)
            t_sync = None
    lat.sort()
    measured(period_s=period_s, sync_capture=interval_stats(syncs, period_s), sync_rig=loop["sync_interval"],
             rms_error_deg=rms, max_error_deg=round(loop["max_error_deg"], 4), overruns=loop["overruns"],
             final_q_deg=round(loop["final_q_deg"], 3), missing_pdos=missing, late_pdos=loop["stats"]["late_pdos"],
             rpdo_after_tpdos=f"{in_order}/{len(between)}",
             tpdo_latency_us={"mean": round(loop["stats"]["mean_pdo_latency_us"], 1), "max": loop["stats"]["max_pdo_latency_us"]},
             rpdo_after_sync_us={"p50": lat[len(lat) // 2], "p99": lat[int(0.99 * (len(lat) - 1))], "max": lat[-1]} if lat else None,
             wake_late=loop["wake_late"])
    finish()


def after_start(frames):
    """The frames from NMT Start on (the loop's cycle k is the (k+1)-th SYNC after it)."""
    starts = [f.t for f in frames if f.text in ("000#0101", "000#0102")]
    t_start = max(starts) if starts else 0
    return [f for f in frames if f.t >= t_start]


def causes(sim):
    """The simulator's cause events in order: (SYNC number, text). In lockstep the event's
    simulated time is SYNCs x period, so the SYNC number is exact."""
    period = sim["sim_time_s"] / sim["syncs"] if sim.get("syncs") else 0.001
    out = []
    for e in sim["events"]:
        if " inject " in e or "lost (consumer" in e:
            t = float(e.split()[0][2:])
            out.append((int(round(t / period)), e.split(" ", 2)[2]))
    return out


def fault_checks(frames, loop, sim, expected):
    """Per latched fault: the RPDO1s from its detection cycle up to its reset cycle are all
    safe (the first one included); the cycles from the simulator's cause to the detection."""
    faults = loop["faults"]
    got = [f["fault"] for f in faults]
    check(got == expected, f"faults {got}, expected {expected}")
    check(loop["faults_persisted_until_reset"], "a fault did not stay latched until reset_fault")
    after = after_start(frames)
    syncs = [f.t for f in after if f.id == 0x080]
    rpdos = [(f.t, rpdo(f)) for f in after if rpdo(f)]
    cause = causes(sim)
    rows = []
    for i, f in enumerate(faults):
        k = f["cycle"]
        r = f.get("reset_cycle")
        if not check(k < len(syncs), f"fault {i}: cycle {k} beyond the {len(syncs)} SYNCs captured"):
            continue
        # Cycle k's RPDO1 is the first after cycle k-1's, which follows SYNC k-1 (nothing was
        # latched in cycle k-1, so its RPDO1 came from write, after its SYNC). It may precede
        # SYNC k (detected in begin_cycle's drain) or follow it (detected in read).
        t0 = syncs[k - 1] if k >= 1 else 0
        t1 = syncs[r + 1] if r is not None and r + 1 < len(syncs) else 1 << 62
        window = [x for t, x in rpdos if t0 < t < t1][1 if k >= 1 else 0:]
        check(window and safe(window[0]), f"fault {i} {f['fault']}: RPDO1 of the detection cycle {k} is {window[:1]}")
        bad = [x for x in window if not safe(x)]
        check(not bad, f"fault {i} {f['fault']}: {len(bad)} unsafe RPDO1 before reset_fault: {bad[:3]}")
        row = {"fault": f["fault"], "detected_cycle": k, "rpdos_until_reset": len(window),
               "all_safe": not bad, "first_rpdo": "%04X/%d" % window[0] if window else None}
        if i < len(cause):
            n, text = cause[i]
            c = n - 1  # the cycle whose SYNC was number n
            row["cause"] = text
            row["cycles_cause_to_detection"] = k - c
            if 0 <= c < len(syncs):
                row["ms_cause_to_detection"] = round((syncs[k] - syncs[c]) / 1e6, 2)
        if f["kind"] == "heartbeat_timeout":
            node = int(f["fault"].split("node: ")[1].split()[0])
            hb = [t for t in (g.t for g in frames if g.id == 0x700 + node) if t <= syncs[k]]
            if hb:
                row["ms_last_heartbeat_to_detection"] = round((syncs[k] - hb[-1]) / 1e6, 2)
        rows.append(row)
    return rows


def cmd_faults(d, *expected):
    frames = parse(f"{d}/bus.log")
    loop = load(f"{d}/loop.json")
    sim = load(f"{d}/sim.json")
    check(loop.get("bring_up_error") is None, f"bring-up failed: {loop.get('bring_up_error')}")
    rows = fault_checks(frames, loop, sim, list(expected))
    check(sim["joints"][0]["torque_while_disabled"] == 0, "torque applied outside Operation enabled")
    # no automatic fault reset: every rising edge of bit 7 is in the cycle after a reset_fault
    after = after_start(frames)
    resets = {f["reset_cycle"] for f in loop["faults"] if "reset_cycle" in f}
    cycle, prev, unexplained = -1, 0, []
    for f in after:
        if f.id == 0x080:
            cycle += 1
        r = rpdo(f)
        if r:
            if r[0] & 0x80 and not prev & 0x80 and (cycle - 1) not in resets:
                unexplained.append(cycle)
            prev = r[0]
    check(not unexplained, f"fault-reset edges in cycles {unexplained} not right after a reset_fault call")
    for r in rows:
        measured(**r)
    measured(drive_faults=sim["joints"][0]["faults"], drive_fault_resets=sim["joints"][0]["fault_resets"],
             enable_entries=sim["joints"][0]["enable_entries"], recoveries=loop["recoveries"], overruns=loop["overruns"])
    finish()


def cmd_bus_off(d):
    frames = parse(f"{d}/bus.log")
    loop = load(f"{d}/loop.json")
    sim = load(f"{d}/sim.json")
    errs = [f for f in frames if f.id & ERR_FLAG]
    print("error frames in the capture:", [f.text for f in errs])
    off = [f for f in errs if f.id & 0x40]
    restarted = [f for f in errs if f.id & 0x100]
    if not check(off and restarted, "vcan did not deliver the emulated error frames (CAN_ERR_BUSOFF / CAN_ERR_RESTARTED)"):
        finish()
    check(sim["error_frames"] == 2, f"the simulator sent {sim['error_frames']} error frames")
    rows = fault_checks(frames, loop, sim, ["BusError { class: 64 }"])
    f0 = loop["faults"][0] if loop["faults"] else {}
    t_on = restarted[0].t
    t_reset = f0.get("reset_wall_ns")
    check(t_reset is not None and t_reset > t_on, "reset_fault was not called after the restart")
    t_reset = t_reset or (1 << 62)
    quiet = [f for f in frames if t_on <= f.t < t_reset]
    cws = [rpdo(f) for f in quiet if rpdo(f)]
    check(cws and all(r == (0, 0) for r in cws), f"between the restart and reset_fault: RPDO1s {sorted(set(cws))[:5]}")
    check(not any(operation_enabled(statusword(f)) for f in quiet), "the drive was in Operation enabled after the restart")
    n_sync = sum(1 for f in quiet if f.id == 0x080)
    check(n_sync >= 100, f"only {n_sync} cycles observed between the restart and reset_fault")
    later = [f for f in frames if f.t >= t_reset]
    check(any(operation_enabled(statusword(f)) for f in later), "not enabled again after reset_fault + set_enabled(true)")
    check(sim["joints"][0]["enable_entries"] == 2, f"enable entries {sim['joints'][0]['enable_entries']} (want 2)")
    for r in rows:
        measured(**r)
    measured(cycles_after_restart_without_enable=n_sync, rpdos_after_restart_all_disable=len(cws))
    finish()


def cmd_python_drive(d):
    frames = parse(f"{d}/bus.log")
    loop = load(f"{d}/loop.json")
    ran_clean(loop)
    check(any(operation_enabled(statusword(f)) for f in frames), "the Python drive never reported Operation enabled")
    moving = [rpdo(f) for f in frames if rpdo(f) and rpdo(f)[1] != 0]
    check(len(moving) > 100, f"only {len(moving)} RPDO1 with torque")
    tq = [f for f in frames if f.id == 0x281 and len(f.data) == 6 and f.data[4:6] != b"\0\0"]
    check(len(tq) > 100, "the Python drive never reported a torque actual")
    rms = loop["rms_error_deg"]
    check(rms is not None and rms < 2.0, f"RMS tracking error {rms}° (want < 2°)")
    measured(bring_up_s=loop["bring_up_s"], rms_error_deg=rms, overruns=loop["overruns"], sync_rig=loop["sync_interval"],
             missing_pdos=loop["stats"]["missing_pdos"], tpdo_latency_us=loop["stats"]["mean_pdo_latency_us"],
             max_tpdo_latency_us=loop["stats"]["max_pdo_latency_us"], rpdos_with_torque=len(moving))
    finish()


def cmd_lossy(d, period_s, mode="native"):
    """Case 14: exo-rig-sim drops each TPDO with probability ~5 %. The rig counts every loss as
    a missing TPDO of its cycle, holds the last good value, raises nothing (missing_pdo_limit in
    a row never happens), and the knee still follows the reference."""
    vm = mode == "vm"
    loop = load(f"{d}/loop.json")
    sim = load(f"{d}/sim.json")
    ran_clean(loop)
    rms = loop["rms_error_deg"]
    check(rms is not None and rms < 1.0, f"RMS tracking error {rms}° under 5 % loss (want < 1°)")
    lost, sent = sim["tpdos_lost"], sim["tpdos"]
    frac = lost / (lost + sent) if lost + sent else 0.0
    check(0.035 <= frac <= 0.065, f"the simulator lost {lost} of {lost + sent} TPDOs ({frac:.2%}), want ~5 %")
    missing = loop["stats"]["missing_pdos"]
    # A lost TPDO is missing in its cycle, unless a late frame of the cycle before arrived in
    # the window instead (jitter in the VM); on top, the VM's own late frames.
    extra = (0.10 if vm else 0.01) * 3 * loop["cycles"]
    check(missing >= 0.9 * lost, f"the rig counted {missing} missing TPDOs for {lost} lost")
    check(missing <= lost + extra, f"the rig counted {missing} missing TPDOs for {lost} lost (+{extra:.0f} allowed)")
    check(sim["joints"][0]["torque_while_disabled"] == 0, "torque applied outside Operation enabled")
    check(sim["joints"][0]["enable_entries"] == 1, f"enable entries {sim['joints'][0]['enable_entries']}")
    measured(tpdos_lost=lost, tpdos_sent=sent, lost_fraction=round(frac, 4), missing_pdos=missing,
             missing_per_cycle=round(missing / loop["cycles"], 4), missing_total=loop["stats"].get("missing_total"),
             late_pdos=loop["stats"]["late_pdos"], rms_error_deg=rms, max_error_deg=round(loop["max_error_deg"], 4),
             overruns=loop["overruns"])
    finish()


def cmd_error_counters(d, tx, rx):
    """Case 15: an error-warning error frame (counters in data 6/7) is counted and the drive
    stays enabled; the error-passive one later latches BusError, the RPDO1 of its detection
    cycle and every later one is safe."""
    tx, rx = int(tx), int(rx)
    frames = parse(f"{d}/bus.log")
    loop = load(f"{d}/loop.json")
    sim = load(f"{d}/sim.json")
    check(loop.get("bring_up_error") is None, f"bring-up failed: {loop.get('bring_up_error')}")
    errs = [f for f in frames if f.id & ERR_FLAG]
    print("error frames in the capture:", [f.text for f in errs])
    crtl = [f for f in errs if f.id & 0x004 and len(f.data) == 8]
    warn = [f for f in crtl if f.data[1] & 0x0C and not f.data[1] & 0x30]
    passive = [f for f in crtl if f.data[1] & 0x30]
    if not check(warn and passive, "vcan did not deliver the emulated warning and passive error frames"):
        finish()
    check(sim["error_frames"] == 2, f"the simulator sent {sim['error_frames']} error frames")
    st = loop["stats"]
    check(st["error_warnings"] >= 1, f"error warnings counted: {st['error_warnings']}")
    check(st["error_passives"] >= 1, f"error-passive frames counted: {st['error_passives']}")
    check(st["max_tx_error_counter"] == tx and st["max_rx_error_counter"] == rx,
          f"error counters max {st['max_tx_error_counter']}/{st['max_rx_error_counter']}, want {tx}/{rx}")
    # between the warning and the passive frame the drive was still driven
    between = [f for f in frames if warn[0].t < f.t < passive[0].t]
    check(any(operation_enabled(statusword(f)) for f in between), "the drive was not enabled after the warning")
    driven = [r for r in (rpdo(f) for f in between) if r and not safe(r)]
    check(driven, "no enabling RPDO1 between the warning and the passive frame: the warning stopped the drive")
    # the passive one: the only fault, with its cause
    only_passive = dict(sim, events=[e for e in sim["events"] if "ErrorWarning" not in e])
    rows = fault_checks(frames, loop, only_passive, [f"BusError {{ class: {0x204} }}"])
    for r in rows:
        measured(**r)
    measured(error_warnings=st["error_warnings"], error_passives=st["error_passives"],
             max_tx_error_counter=st["max_tx_error_counter"], max_rx_error_counter=st["max_rx_error_counter"],
             enabled_rpdos_between_warning_and_passive=len(driven))
    finish()


def cmd_spoof(d):
    """Case 16: cansend puts RPDO1 0x201 frames (controlword 0x001F: bit 4, which exod never
    sets, marks them) on the bus during a closed-loop run. The rig latches BusConflict; from
    its detection cycle on, every RPDO1 exod sends is Disable voltage / zero torque."""
    frames = parse(f"{d}/bus.log")
    loop = load(f"{d}/loop.json")
    sim = load(f"{d}/sim.json")
    check(loop.get("bring_up_error") is None, f"bring-up failed: {loop.get('bring_up_error')}")
    spoof = [f for f in frames if rpdo(f) and rpdo(f)[0] & 0x10]
    ours = [f for f in frames if not (rpdo(f) and rpdo(f)[0] & 0x10)]
    if not check(len(spoof) >= 1, "no spoofed 0x201 frame in the capture"):
        finish()
    t_spoof = spoof[0].t
    rows = fault_checks(ours, loop, dict(sim, events=[]), [f"BusConflict {{ cob_id: {0x201} }}"])
    after = after_start(ours)
    syncs = [f.t for f in after if f.id == 0x080]
    before = [rpdo(f) for f in after if rpdo(f) and f.t < t_spoof]
    check(any(not safe(r) for r in before), "exod was not driving the knee before the spoofed frames")
    # exod's RPDO1s from the first spoofed frame to its first safe one (at most this cycle's)
    first = [rpdo(f) for f in after if rpdo(f) and f.t > t_spoof]
    n_unsafe = next((i for i, r in enumerate(first) if safe(r)), len(first))
    check(n_unsafe <= 1, f"{n_unsafe} enabling RPDO1s from exod after the spoofed frame (at most the one of its cycle)")
    check(first and all(safe(r) for r in first[n_unsafe:]), "an enabling RPDO1 from exod after the first safe one")
    c = sum(1 for t in syncs if t <= t_spoof) - 1  # the cycle in which the spoofed frame came
    st = loop["stats"]
    check(st["foreign_frames"] >= 1, f"foreign frames counted: {st['foreign_frames']}")
    for r in rows:
        if loop["faults"]:
            r["cycles_spoof_to_detection"] = loop["faults"][0]["cycle"] - c
        measured(**r)
    measured(spoofed_frames=len(spoof), foreign_frames=st["foreign_frames"], unsafe_rpdos_after_spoof=n_unsafe,
             drive_enable_entries=sim["joints"][0]["enable_entries"], final_drive_state=sim["joints"][0]["state"])
    finish()


def main():
    cmds = {"bring-up": cmd_bring_up, "closed-loop": cmd_closed_loop, "faults": cmd_faults,
            "bus-off": cmd_bus_off, "python-drive": cmd_python_drive, "lossy": cmd_lossy,
            "error-counters": cmd_error_counters, "spoof": cmd_spoof}
    run_commands(cmds, __doc__)


if __name__ == "__main__":
    main()
