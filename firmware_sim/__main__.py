"""``python -m firmware_sim``: serve the emulated bridge, or show a twin's parameters.

    python -m firmware_sim serve --pty                 # prints the device path, e.g. /dev/pts/7
    python -m firmware_sim serve --tcp 0               # prints the port; open socket://127.0.0.1:PORT
    python -m firmware_sim serve --pty --twin p753_e501 --seed 3 --realtime
    python -m firmware_sim serve --tcp 5555 --echo     # a bare echo device (transport tests, raw baseline)
    python -m firmware_sim inspect --twin p753_e501    # print the twin's parameters

The first line on stdout is the path or the port, flushed before serving starts, so that a
parent process can read it; everything else (connections, lost links) goes to stderr.
SIGTERM and SIGINT stop the server cleanly.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from typing import Sequence

from firmware_sim.serve import ByteDevice, print_ready, serve_pty, serve_tcp


def build_device(args: argparse.Namespace) -> ByteDevice:
    """The device a server drives: the emulated firmware, or an echo device."""
    if args.echo:
        from firmware_sim.echo import EchoDevice

        return EchoDevice(tick_s=args.echo_tick)
    if args.paced_echo is not None:
        from firmware_sim.echo import PacedEchoDevice

        return PacedEchoDevice(rate_hz=args.paced_echo)
    try:
        from firmware_sim.firmware import make_device  # type: ignore[attr-defined]
    except ImportError as exc:
        raise SystemExit(f"firmware_sim: the emulated firmware is not available ({exc}); use --echo") from exc
    return make_device(twin=args.twin, seed=args.seed, realtime=args.realtime)


def set_realtime_priority(priority: int) -> str | None:
    """Run this process under SCHED_FIFO at ``priority`` (1..99), as ``chrt -f`` would.

    Returns None on success, else why not (no permission: needs root or CAP_SYS_NICE).
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        return str(exc)
    return None


def _cmd_serve(args: argparse.Namespace) -> int:
    from piezo_hil.hal.rt import apply_realtime

    device = build_device(args)
    if args.rt_priority is not None:
        why = set_realtime_priority(args.rt_priority)
        if why is not None:
            print(f"firmware_sim serve: cannot run SCHED_FIFO {args.rt_priority} ({why}); "
                  "serving at normal priority", file=sys.stderr, flush=True)
    import gc

    gc.collect()
    gc.freeze()   # what is built so far (twin, firmware, numpy, scipy) is never scanned again
    settings = apply_realtime(cpu=args.pin, gc_off=args.gc_off,
                              timer_slack_ns=1 if args.realtime or args.paced_echo is not None else None)
    print(f"firmware_sim serve: {settings.describe()}; spin {args.spin_us:g} us", file=sys.stderr, flush=True)
    spin_s = args.spin_us * 1e-6

    def on_signal(signum: int, _frame: object) -> None:
        raise _Stop(signum)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        if args.pty:
            serve_pty(device, on_ready=print_ready, spin_s=spin_s)
        else:
            serve_tcp(device, port=args.tcp, host=args.host, on_ready=lambda p: print_ready(str(p)), spin_s=spin_s)
    except _Stop:
        pass
    except OSError as exc:
        where = "a pty" if args.pty else f"{args.host}:{args.tcp}"
        print(f"firmware_sim serve: cannot serve on {where}: {exc.strerror or exc}", file=sys.stderr, flush=True)
        return 1
    return 0


class _Stop(Exception):
    """Raised by the SIGTERM/SIGINT handler to leave the serving loop at once."""


def _cmd_inspect(args: argparse.Namespace) -> int:
    try:
        from firmware_sim import twin as twin_mod  # type: ignore[attr-defined]
    except ImportError as exc:
        raise SystemExit(f"firmware_sim inspect: the twin is not available ({exc})") from exc
    params = twin_mod.load_twin_params(args.twin)
    describe = getattr(twin_mod, "describe_params", None)
    if callable(describe):
        print(describe(params))
        return 0
    import dataclasses

    if dataclasses.is_dataclass(params):
        _print_tree(dataclasses.asdict(params))
    else:
        print(params)
    return 0


def _print_tree(d: dict[str, object], indent: str = "") -> None:
    for key, value in d.items():
        if isinstance(value, dict):
            print(f"{indent}{key}:")
            _print_tree(value, indent + "  ")
        else:
            print(f"{indent}{key} = {value}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m firmware_sim", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)

    serve = sub.add_parser("serve", help="serve the emulated bridge on a pty or a TCP port")
    where = serve.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal; prints its path")
    where.add_argument("--tcp", type=int, metavar="PORT", help="serve on a loopback TCP port (0: pick one); prints it")
    serve.add_argument("--host", default="127.0.0.1", help="address to bind with --tcp (default 127.0.0.1)")
    serve.add_argument("--twin", default="p753_e501", help="twin parameter set (bundled name or path)")
    serve.add_argument("--seed", type=int, default=0, help="noise seed (same seed, same codes)")
    serve.add_argument("--realtime", action="store_true", help="pace the firmware by the wall clock (default lockstep)")
    serve.add_argument("--echo", action="store_true", help="serve an echo device instead of the firmware")
    serve.add_argument("--echo-tick", type=float, default=None, metavar="S",
                       help="with --echo: also send one '.' every S seconds (exercises real-time polling)")
    serve.add_argument("--paced-echo", type=float, default=None, metavar="HZ",
                       help="serve a raw paced servo loop (16-byte samples at HZ, misses counted) instead")
    serve.add_argument("--rt-priority", type=int, default=None, metavar="N",
                       help="serve under SCHED_FIFO priority N (1..99), as a real-time bench would; needs root "
                            "or CAP_SYS_NICE")
    serve.add_argument("--pin", type=int, default=None, metavar="CPU",
                       help="pin the server to this CPU (os.sched_setaffinity); give the host another one")
    serve.add_argument("--gc-off", action="store_true",
                       help="freeze the heap and turn the garbage collector off while serving (no gc pauses)")
    serve.add_argument("--spin-us", type=float, default=0.0, metavar="US",
                       help="poll without sleeping for the last US microseconds before each real-time tick "
                            "(punctual ticks at the cost of CPU; default 0: sleep in select)")
    serve.set_defaults(func=_cmd_serve)

    inspect = sub.add_parser("inspect", help="print a twin's parameters")
    inspect.add_argument("--twin", default="p753_e501", help="twin parameter set (bundled name or path)")
    inspect.set_defaults(func=_cmd_inspect)

    args = parser.parse_args(argv)
    if getattr(args, "paced_echo", None) is not None and not args.paced_echo > 0:
        parser.error(f"--paced-echo {args.paced_echo}: the rate must be > 0 Hz")
    if getattr(args, "rt_priority", None) is not None and not 1 <= args.rt_priority <= 99:
        parser.error(f"--rt-priority {args.rt_priority}: SCHED_FIFO priorities are 1..99")
    if getattr(args, "spin_us", None) is not None and not 0.0 <= args.spin_us <= 100_000:
        parser.error(f"--spin-us {args.spin_us}: 0..100000 us")
    if getattr(args, "pin", None) is not None and not 0 <= args.pin < (os.cpu_count() or 1):
        parser.error(f"--pin {args.pin}: this machine has CPUs 0..{(os.cpu_count() or 1) - 1}")
    if getattr(args, "tcp", None) is not None and not 0 <= args.tcp <= 65535:
        parser.error(f"--tcp {args.tcp}: a port is 0..65535")
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
