"""Decode throughput of every registered device model, and its CPU cost at full rate.

For each model with a registered driver and simulator, the simulator's state machine
makes the bytes (CAN frames, HID reports) of ``SECONDS`` seconds of streaming at the
largest configuration the device allows (12 sensors where the device can have 12), and
the driver's offline decoder (``decoder_for``) decodes them, repeatedly, on one core.

Serial devices are brought into stream mode by their own driver's handshake over the
simulator's pseudo-terminal (with the handshake's waits shortened), then the pty server
is stopped and the state machine is run on a virtual clock with the UART paced at
10 bits per byte, so the stream has the device's real frame rate (a 12-bird Flock at
115200 baud is link-bound at about 64 frames/s). CAN and HID simulators stream from
power-up and are run on a virtual clock directly.

Figures per model: frames/s and sensor records/s decoded, bytes/s, the device's own
frame rate in that configuration, and the share of one core the decoding takes at that
rate (CPU time per second of stream); for CAN models also the decoder's CPU time per CAN
message (``feed``), the figure the SLCAN soak's reader budget is made of. JSON to
``benchmarks/results/latest/decode.json``.

For a decoder that tells how many bytes its next frame still needs (``bytes_to_frame``:
the Flock), the stream is also read as the daemon's host thread reads the port
(``HostedStream``: a read once that many bytes are in, the first of two
``WAKE_AHEAD_S`` before the frame's end when it needs more than twice that, plus
``HOSTED_WAKE_S`` of wake-up), and the decode time per frame is given warm (every read
right after the last) and cold (``COLD_EVICT_BYTES`` of memory read between two reads, as
the daemon's other work does in the 15.6 ms between two Flock frames): the per-frame cost
the daemon sees, where the Python and numpy calls on cold caches dominate. For the Flock
the same reads also go through the daemon's whole read path on a pty (``HostedStream``:
VMIN, the read through the recordable serial link, decoding, plausibility, hand-over,
rearm), its CPU time per frame warm and cold.

``python benchmarks/bench_decode.py [MODEL ...]`` (default: every registered model).
"""

from __future__ import annotations

import json
import logging
import sys
import time
import tomllib
from dataclasses import dataclass, field
from importlib import import_module
from pathlib import Path
from typing import Any

import numpy as np
from _results import results_dir

HERE = Path(__file__).resolve().parent
RESULTS = results_dir()
SECONDS = 20.0  # virtual seconds of stream per model
MIN_BENCH_S = 1.0  # decode repeatedly for at least this long
#: the daemon's hosted reads: wake-ahead before a frame's end (drivers/device.py), the
#: largest VMIN, and the time from the wanted byte to the read (host thread wake-up)
WAKE_AHEAD_S = 0.003
VMIN_MAX = 255
HOSTED_WAKE_S = 100e-6
#: memory read between two hosted reads for the cold figure (beyond L2)
COLD_EVICT_BYTES = 2 << 20
HOSTED_REPEATS = 7

log = logging.getLogger("bench_decode")


@dataclass
class Plan:
    """How to make one model's stream: simulator and driver settings."""

    sensors: int
    sim_kwargs: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)


# Handshake waits are shortened (the simulators answer at once); the stream itself is the
# device's own.
PLANS: dict[str, Plan] = {
    "flock": Plan(12, {"birds": 12, "autoconfig_s": 0.05},
                  {"birds": 12, "reset_high_s": 0.01, "reset_low_s": 0.01,
                   "point_wait_s": 0.2, "autoconfig_wait_s": 0.2, "status_wait_s": 0.2}),
    "fastrak": Plan(4, {"stations": 4, "reset_delay_s": 0.1},
                    {"stations": 4, "char_gap": 0.02, "reset_wait": 0.1, "silence": 0.2,
                     "status_wait": 0.3, "filter_gap": 0.05}),
    "liberty": Plan(12, {"stations": 12, "reset_delay_s": 0.1},
                    {"stations": 12, "char_gap": 0.02, "reset_wait": 0.1, "silence": 0.2,
                     "reply_wait": 0.3, "filter_gap": 0.05}),
    "xsens-can": Plan(12, {"sensors": 12}, {"sensors": 12}),
    "hydra": Plan(2),
}


def simulator_class(model: str) -> Any:
    """The simulator registered for ``model`` (from pyproject.toml's declaration when the
    installed metadata predates the group)."""
    from mocapd.drivers import registry

    try:
        return registry.get_simulator(model)
    except registry.UnknownModelError:
        declared = tomllib.loads((HERE.parent / "pyproject.toml").read_text())["project"][
            "entry-points"].get(registry.SIMULATOR_GROUP, {})
        if model not in declared:
            raise
        module, _, name = declared[model].partition(":")
        return getattr(import_module(module), name)


# -- making the streams ------------------------------------------------------------------


def serial_stream(driver_cls: Any, sim_cls: Any, plan: Plan) -> tuple[list[tuple[bytes, int]],
                                                                       float]:
    """(chunks with the receive time of their last byte, virtual seconds)."""
    from mocapd.drivers.device import Device, DeviceState

    sim = sim_cls(**plan.sim_kwargs).start()
    frames = []
    driver = driver_cls(driver_cls.model, plan.settings)
    device = Device(driver, {"port": sim.path, "baudrate": sim.device.baudrate},
                    frames.append, watchdog_s=5.0)
    device.start()
    try:
        if not device.wait_for_state(DeviceState.STREAMING, 120.0):
            raise RuntimeError(f"{driver_cls.model}: handshake failed: "
                               f"{device.stats().last_error}")
        deadline = time.monotonic() + 5.0
        while len(frames) < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        sim.stop()  # the state machine stays in stream mode
        device.stop(2.0)
    return run_uart(sim.device, time.monotonic(), SECONDS)


def run_uart(dev: Any, t0: float, seconds: float) -> tuple[list[tuple[bytes, int]], float]:
    """Run a serial state machine on a virtual clock with its UART paced at 8N1."""
    byte_s = 10.0 / dev.baudrate
    wire_free = t0
    t = t0
    end = t0 + seconds
    out: list[tuple[bytes, int]] = []
    while t < end:
        backlog = max(0, int((wire_free - t) / byte_s + 1e-6))
        data = dev.transmit(t, backlog)
        if data:
            wire_free = max(wire_free, t) + len(data) * byte_s
            out.append((bytes(data), int(wire_free * 1e9)))
        nxt = dev.next_deadline(t)
        if nxt is None:
            break
        # A device waiting for its UART to drain asks again when the wire is free.
        t = max(nxt, t + 1e-6) if nxt > t else max(wire_free, t + byte_s)
    return out, seconds


def can_stream(sim_cls: Any, plan: Plan) -> tuple[list[tuple[Any, int]], float]:
    import can

    sim = sim_cls(**plan.sim_kwargs)
    bus = sim.bus
    for node in bus.nodes:
        node.start_time = 0.0
        node.next_sample = 0.0
    t = 0.0
    out = []
    while t < SECONDS:
        for frame in bus.due_frames(t, 0):
            msg = can.Message(timestamp=t, arbitration_id=frame.arbitration_id,
                              data=frame.data, is_extended_id=frame.extended)
            out.append((msg, int(t * 1e9)))
        nxt = bus.next_deadline(t)
        if nxt is None:
            break
        t = max(nxt, t + 1e-9)
    return out, SECONDS


def hid_stream(sim_module: Any) -> tuple[list[tuple[bytes, int]], float]:
    """Hydra motion reports packed by the simulator's encoder, two controllers moving."""
    rate = float(getattr(sim_module, "RATE_HZ", 250.0))
    n = int(SECONDS * rate)
    t = np.arange(n) / rate
    out = []
    for i in range(n):
        a = 0.5 * t[i]
        pos = np.array([[0.1 * np.cos(a), 0.05, 0.3], [-0.1, 0.05 * np.sin(a), 0.3]])
        quat = np.array([[np.cos(a / 2), 0.0, np.sin(a / 2), 0.0], [1.0, 0.0, 0.0, 0.0]])
        out.append((sim_module.encode_report(pos, quat), int(t[i] * 1e9)))
    return out, SECONDS


# -- decoding ----------------------------------------------------------------------------


def bench_decoder(driver_cls: Any, plan: Plan, items: list[tuple[Any, int]],
                  stream_s: float) -> dict[str, Any]:
    nbytes = sum(len(x.data) if hasattr(x, "arbitration_id") else len(x) for x, _ in items)
    wall = cpu = 0.0
    reps = 0
    frames = 0
    faults: dict[str, int] = {}
    while wall < MIN_BENCH_S or reps < 3:
        decoder = driver_cls.decoder_for(driver_cls.model, plan.settings)
        feed = decoder.feed
        w0, c0 = time.perf_counter(), time.process_time()
        count = 0
        for item, received_ns in items:
            count += len(feed(item, received_ns))
        wall += time.perf_counter() - w0
        cpu += time.process_time() - c0
        reps += 1
        frames = count
        faults = decoder.faults.snapshot()
        if reps >= 50:
            break
    if not frames:
        raise RuntimeError(f"{driver_cls.model}: the decoder returned no frame "
                           f"(faults {faults})")
    per_rep_cpu = cpu / reps
    device_rate = frames / stream_s
    return {
        "sensors": plan.sensors,
        "stream_seconds": stream_s,
        "frames": frames,
        "bytes": nbytes,
        "device_frame_rate_hz": round(device_rate, 2),
        "decode_frames_per_s": round(frames * reps / wall, 1),
        "decode_records_per_s": round(frames * plan.sensors * reps / wall, 1),
        "decode_bytes_per_s": round(nbytes * reps / wall, 1),
        "cpu_share_of_one_core_at_device_rate": round(per_rep_cpu / stream_s, 5),
        "repetitions": reps,
        "faults": faults,
    }


def hosted_reads(decoder: Any, items: list[tuple[bytes, int]],
                 baudrate: float) -> list[tuple[bytes, int]]:
    """``items`` (chunks with the receive time of their last byte) re-cut into the reads
    the daemon's host thread makes: when ``wanted`` bytes are in (what the frame still
    needs, less ``WAKE_AHEAD_S`` of the line for a first read when it needs more than
    twice that), ``HOSTED_WAKE_S`` later, everything in by then."""
    byte_ns = 10e9 / baudrate
    data = b"".join(chunk for chunk, _ in items)
    arrival = np.concatenate([ns - byte_ns * np.arange(len(chunk) - 1, -1, -1)
                              for chunk, ns in items])
    ahead = int(np.ceil(baudrate / 10 * WAKE_AHEAD_S))
    reads: list[tuple[bytes, int]] = []
    k = 0
    while k < len(data):
        needed = max(1, int(decoder.bytes_to_frame()))
        wanted = min(needed - ahead if needed > 2 * ahead else needed, VMIN_MAX)
        due = k + wanted - 1
        if due >= len(data):
            break
        read_at = arrival[due] + HOSTED_WAKE_S * 1e9
        end = int(np.searchsorted(arrival, read_at, side="right"))
        chunk = data[k:end]
        reads.append((chunk, int(read_at)))
        decoder.feed(chunk, int(read_at))
        k = end
    return reads


def bench_hosted(driver_cls: Any, plan: Plan, reads: list[tuple[bytes, int]]) -> dict[str, Any]:
    """Decode time per frame of the hosted reads, warm and cold (best of repeats)."""
    evict = np.ones(COLD_EVICT_BYTES, dtype=np.uint8)
    best = {"warm": float("inf"), "cold": float("inf")}
    frames = 0
    for _ in range(HOSTED_REPEATS):
        for kind in best:
            decoder = driver_cls.decoder_for(driver_cls.model, plan.settings)
            feed = decoder.feed
            total = 0
            frames = 0
            for chunk, received_ns in reads:
                if kind == "cold":
                    evict.sum()
                t0 = time.perf_counter_ns()
                frames += len(feed(chunk, received_ns))
                total += time.perf_counter_ns() - t0
            best[kind] = min(best[kind], total / max(frames, 1) / 1000)
    return {
        "hosted_reads_per_frame": round(len(reads) / max(frames, 1), 3),
        "hosted_us_per_frame_warm": round(best["warm"], 2),
        "hosted_us_per_frame_cold": round(best["cold"], 2),
    }


def bench_hosted_path(driver_cls: Any, plan: Plan,
                      reads: list[tuple[bytes, int]]) -> dict[str, Any]:
    """CPU time per frame of the daemon's whole read path, warm and cold (best of
    repeats): the hosted reads written to a pty, each read as the daemon's host thread
    reads it once the port reports readable (``HostedStream.on_readable``: the VMIN
    lowered, the read through the recordable serial link, the decoding, the plausibility
    stage, the hand-over to ``on_frame``; then ``rearm``: the VMIN for the next read),
    the thread's CPU time (system calls included) from the readable port to the rearmed
    one."""
    import os
    import select
    import tty

    from mocapd.daemon.config import DeviceConfig
    from mocapd.daemon.service import DeviceRecording
    from mocapd.drivers.device import Device, HostedStream, _StoppableLink
    from mocapd.drivers.transports.serial_link import SerialLink

    evict = np.ones(COLD_EVICT_BYTES, dtype=np.uint8)
    best = {"warm": float("inf"), "cold": float("inf")}
    for _ in range(HOSTED_REPEATS):
        for kind in best:
            master, slave = os.openpty()
            tty.setraw(slave)
            port = os.ttyname(slave)
            link = SerialLink(port)
            os.close(slave)
            frames: list[Any] = []
            driver = driver_cls(driver_cls.model, plan.settings)
            device = Device(driver, {"port": port}, frames.append)
            recording = DeviceRecording(
                DeviceConfig(name=driver_cls.model, model=driver_cls.model,
                             link={"port": port}), "serial", plan.sensors)
            stream = HostedStream(device, _StoppableLink(recording.wrap(link), device._stop,
                                                         "serial"), link.fileno())
            poller = select.poll()
            poller.register(stream.fd, select.POLLIN)
            stream.rearm()
            total = 0
            try:
                for chunk, _ in reads:
                    os.write(master, chunk)
                    if not poller.poll(2000):
                        raise RuntimeError("the pty did not report the read readable")
                    if kind == "cold":
                        evict.sum()
                    t0 = time.thread_time_ns()
                    stream.on_readable()
                    stream.rearm()
                    total += time.thread_time_ns() - t0
            finally:
                stream.finish()
                link.close()
                os.close(master)
            best[kind] = min(best[kind], total / max(len(frames), 1) / 1000)
    return {
        "read_path_us_per_frame_warm": round(best["warm"], 2),
        "read_path_us_per_frame_cold": round(best["cold"], 2),
    }


def bench_model(model: str, driver_cls: Any) -> dict[str, Any]:
    plan = PLANS.get(model, Plan(1))
    sim_cls = simulator_class(model)
    kind = driver_cls.transport_kind
    if kind == "serial":
        items, stream_s = serial_stream(driver_cls, sim_cls, plan)
    elif kind == "can":
        items, stream_s = can_stream(sim_cls, plan)
    else:
        items, stream_s = hid_stream(import_module(sim_cls.__module__))
    row = {"transport": kind, **bench_decoder(driver_cls, plan, items, stream_s)}
    probe = driver_cls.decoder_for(driver_cls.model, plan.settings)
    if kind == "serial" and hasattr(probe, "bytes_to_frame"):
        baudrate = float(getattr(probe, "baudrate", 0) or 115200.0)
        reads = hosted_reads(probe, items, baudrate)
        row.update(bench_hosted(driver_cls, plan, reads))
        if driver_cls.model == "flock":
            row.update(bench_hosted_path(driver_cls, plan, reads))
    if kind == "can":
        # CPU share = messages a second x cost of one: the cost of one feed call.
        row["decode_us_per_message"] = round(
            1e6 * row["cpu_share_of_one_core_at_device_rate"] * stream_s / len(items), 3)
    return row


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.ERROR)
    from mocapd.drivers import registry

    drivers = registry.driver_classes()
    results: dict[str, Any] = {}
    wanted = list(sys.argv[1:] if argv is None else argv)
    models = registry.registered_models()
    unknown = sorted(set(wanted) - set(models))
    if unknown:
        print(f"bench_decode: unknown model(s) {unknown}; models: {', '.join(models)}",
              file=sys.stderr)
        return 2
    for model in [m for m in models if not wanted or m in wanted]:
        if model not in drivers:
            reason = registry.unavailable_drivers().get(model, "not registered")
            results[model] = {"skipped": f"driver unavailable: {reason}"}
        else:
            try:
                results[model] = bench_model(model, drivers[model])
            except Exception as exc:  # one model's failure must not hide the others
                results[model] = {"skipped": f"{type(exc).__name__}: {exc}"}
        row = results[model]
        if "skipped" in row:
            print(f"{model:10s} skipped: {row['skipped']}")
        else:
            print(f"{model:10s} {row['sensors']:2d} sensors  {row['device_frame_rate_hz']:7.1f} "
                  f"frames/s on the device  decode {row['decode_frames_per_s']:10.0f} frames/s "
                  f"{row['decode_records_per_s']:10.0f} records/s  "
                  f"CPU at device rate {100 * row['cpu_share_of_one_core_at_device_rate']:.2f}%"
                  + (f"  {row['decode_us_per_message']:.2f} us per CAN message"
                     if "decode_us_per_message" in row else "")
                  + (f"  hosted reads ({row['hosted_reads_per_frame']:.2f} a frame): "
                     f"{row['hosted_us_per_frame_warm']:.1f} us a frame warm, "
                     f"{row['hosted_us_per_frame_cold']:.1f} cold"
                     if "hosted_us_per_frame_warm" in row else "")
                  + (f"; the read path on a pty {row['read_path_us_per_frame_warm']:.1f} us "
                     f"warm, {row['read_path_us_per_frame_cold']:.1f} cold"
                     if "read_path_us_per_frame_warm" in row else ""))
    # A 12-sensor rig of FASTRAKs is three units of four stations, each its own device
    # with its own decoder: three times one unit's cost.
    rigs: dict[str, Any] = {}
    fastrak = results.get("fastrak", {})
    if "cpu_share_of_one_core_at_device_rate" in fastrak:
        units = -(-12 // int(fastrak["sensors"]))
        rigs["fastrak_12_sensors"] = {
            "units": units,
            "cpu_share_of_one_core_at_device_rate": round(
                units * fastrak["cpu_share_of_one_core_at_device_rate"], 5)}
        print(f"fastrak x{units} (12 sensors): CPU at device rate "
              f"{100 * rigs['fastrak_12_sensors']['cpu_share_of_one_core_at_device_rate']:.2f}%")
    RESULTS.mkdir(exist_ok=True)
    out = {
        "benchmark": "decode",
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "python": sys.version.split()[0],
        "models": results,
        "rigs_12_sensors": rigs,
    }
    (RESULTS / "decode.json").write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {RESULTS / 'decode.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
