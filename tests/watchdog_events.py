"""Reading the stand-in process's events file (`HIL_SIM_EVENTS`, firmware_sim.server) after
the host was killed, and checking the stop it reports. Every figure in the file is plant time
(the stand-in's own clock), so the checks hold however long this VM stalls either process;
wall-clock time only bounds how long the test waits for the file."""

import time

from firmware_sim.server import AFTER_TRIP_S, REST_RAD_S, read_events


def last_trip(events):
    """The last watchdog trip and every event from the last good host frame before it on;
    None while there is none, or while a host frame cleared it since."""
    trips = [k for k, e in enumerate(events) if e["event"] == "watchdog_trip"]
    if not trips:
        return None
    k = trips[-1]
    trip = events[k]
    after = [e for e in events[k + 1:] if e["event"] != "exit"]
    if any(e["event"] == "watchdog_clear" for e in after):
        return None
    before = [e for e in events[:k] if e["t"] >= trip["last_rx_t"]
              and e["event"].startswith("can_")]
    return trip, before + after


def wait_for_events(path, timeout_s: float = 120.0) -> list[dict]:
    """The events once the last trip's last report (AFTER_TRIP_S[-1] s of plant time after
    it) is in the file; the wall-clock bound only ends a broken run."""
    deadline = time.monotonic() + timeout_s
    while True:
        events = read_events(path) if path.exists() else []
        got = last_trip(events)
        if got and any(e["event"] == "after_trip" and e["since_trip_s"] >= AFTER_TRIP_S[-1]
                       - 1e-6 for e in got[1]):
            return events
        assert time.monotonic() < deadline, f"no full report of a watchdog trip: {events}"
        time.sleep(0.1)


def assert_watchdog_stop(events, can_nodes=()) -> dict:
    """The report of the last trip says: zero DACs within the watchdog time plus one tick of
    the last good host frame, zero from then on, no torque at all once the CAN drives'
    SYNC timeout has passed too, and the plant at rest; each CAN node in `can_nodes` lost
    SYNC within its timeout plus one tick of the last SYNC and quick-stopped to switch on
    disabled. Returns the figures (plant time, s)."""
    trip, after = last_trip(events)
    dt, wd = trip["period_s"], trip["watchdog_s"]
    gap = trip["t"] - trip["last_rx_t"]
    assert wd - 1e-9 <= gap <= wd + dt + 1e-9, trip
    assert trip["dac"] == [0] * 8
    moving = max(abs(v) for row in trip["qd"] for v in row)
    assert moving > 0.02, trip  # the arms were moving when the host died
    samples = [e for e in after if e["event"] == "after_trip"]
    assert [round(e["since_trip_s"], 6) for e in samples] == list(AFTER_TRIP_S)
    for e in samples:
        assert e["dac"] == [0] * 8 and e["dac_max_abs_since_trip"] == 0, e
        assert all(v == 0.0 for row in e["tau"] for v in row), e
    for e in samples[2:]:  # 2 s of plant time after the trip and later: at rest
        assert max(abs(v) for row in e["qd"] for v in row) < REST_RAD_S, e
    rest = [e for e in after if e["event"] == "plant_at_rest"]
    assert rest and rest[0]["since_trip_s"] <= AFTER_TRIP_S[2]
    figures = {"last_rx_t": trip["last_rx_t"], "trip_t": trip["t"], "trip_gap_s": gap,
               "watchdog_s": wd, "period_s": dt, "qd_at_trip_max": moving,
               "at_rest_after_s": rest[0]["since_trip_s"]}
    for node in can_nodes:
        lost = [e for e in after if e["event"] == "can_sync_lost" and e["node"] == node]
        assert lost, f"node {node}: no lost SYNC reported: {after}"
        e = lost[-1]
        sync_gap = e["t"] - e["last_sync_t"]
        assert e["timeout_s"] < sync_gap <= e["timeout_s"] + dt + 1e-9, e
        stops = [q for q in after if q["event"] == "can_quick_stop" and q["node"] == node]
        assert stops and stops[-1]["cause"] == "can_sync_lost", after
        assert stops[-1]["t"] == e["t"] and stops[-1]["state"] == "switch on disabled"
        figures[f"node {node} sync gap_s"] = sync_gap
        figures[f"node {node} sync timeout_s"] = e["timeout_s"]
    return figures
