"""The `piezo-hil` command.

    piezo-hil run                         initialise, identify and track on twin:// (the main job)
    piezo-hil track --set controller.k=8000 --bridge socket://127.0.0.1:5000
    piezo-hil config                      print the effective configuration
    piezo-hil serve                       the long-running controller service
    piezo-hil track --service http://127.0.0.1:8765   the same job, run by a service

Errors are one line on stderr, ``piezo-hil: error: <message>``, and the exit code says what
kind of error it was (see EXIT_CODES and docs/cli.md).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from typing import Any, Callable, Mapping, NoReturn, Sequence, TextIO

from piezo_hil import __version__
from piezo_hil.config import (CONTROLLER_TYPES, PROFILES, RERUN_MODES, TRAJECTORY_KINDS, Config, config_to_toml,
                              describe_keys, load_config, parse_assignment)
from piezo_hil.errors import (BridgeConnectionError, BridgeTimeoutError, ConfigError, DataError, FaultError,
                              LifecycleError, PiezoHilError, ProtocolError, TrajectoryError)
from piezo_hil.jobs import (JobOutcome, JobRegistry, NotAvailable, RecorderFactory, UnknownJob,
                            default_recorder_factory, default_registry, disarm_quietly, run_job)
from piezo_hil.progress import NullProgress, TerminalProgress

PROG = "piezo-hil"

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_CONNECTION = 3
EXIT_PROTOCOL = 4
EXIT_FAULT = 5
EXIT_DATA = 6
EXIT_REFUSED = 7
EXIT_STOPPED = 8
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143

EXIT_CODES: dict[int, str] = {
    EXIT_OK: "success",
    EXIT_INTERNAL: "internal error (a bug: please report it with --debug output)",
    EXIT_USAGE: "usage or configuration error, or a feature not available in this build",
    EXIT_CONNECTION: "cannot reach the bridge or the service, or the link was lost",
    EXIT_PROTOCOL: "protocol error or timeout talking to the bridge or the service",
    EXIT_FAULT: "the bridge reported a fault and went safe",
    EXIT_DATA: "recorded or supplied data, or the trajectory, was refused",
    EXIT_REFUSED: "refused: the service is busy or owned by another client, bad token, or out-of-order command",
    EXIT_STOPPED: "the job was stopped before it finished (stop request, lease lost, service shutdown)",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C); the stage was disarmed",
    EXIT_TERMINATED: "terminated (SIGTERM); the stage was disarmed",
}

# error type name (as the service reports it) -> exit code
_CODE_BY_NAME: dict[str, int] = {
    "ConfigError": EXIT_USAGE, "NotAvailable": EXIT_USAGE, "UnknownJob": EXIT_USAGE, "UsageError": EXIT_USAGE,
    "BridgeConnectionError": EXIT_CONNECTION, "ServiceConnectionError": EXIT_CONNECTION,
    "ProtocolError": EXIT_PROTOCOL, "BridgeTimeoutError": EXIT_PROTOCOL, "ServiceProtocolError": EXIT_PROTOCOL,
    "FaultError": EXIT_FAULT, "DataError": EXIT_DATA, "TrajectoryError": EXIT_DATA,
    "LifecycleError": EXIT_REFUSED, "ServiceRefused": EXIT_REFUSED,
    "JobStopped": EXIT_STOPPED, "Interrupted": EXIT_INTERRUPTED, "Terminated": EXIT_TERMINATED,
}

BridgeFactory = Callable[[str, Config], Any]


class UsageError(PiezoHilError):
    """Bad command-line arguments."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, turned into an exception in the main thread so the job stops and cleans up."""


def exit_code_for(exc: BaseException) -> int:
    """The exit code of an error (see EXIT_CODES)."""
    if isinstance(exc, Terminated):
        return EXIT_TERMINATED
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_INTERRUPTED
    for cls in type(exc).__mro__:
        if cls.__name__ in _CODE_BY_NAME:
            return _CODE_BY_NAME[cls.__name__]
    for cls, code in ((ConfigError, EXIT_USAGE), (BridgeConnectionError, EXIT_CONNECTION),
                      (ProtocolError, EXIT_PROTOCOL), (BridgeTimeoutError, EXIT_PROTOCOL), (FaultError, EXIT_FAULT),
                      (DataError, EXIT_DATA), (TrajectoryError, EXIT_DATA), (LifecycleError, EXIT_REFUSED)):
        if isinstance(exc, cls):
            return code
    return EXIT_INTERNAL


def default_bridge_factory(url: str, config: Config) -> Any:
    """Open the bridge at `url` through the HAL's URL registry."""
    try:
        from piezo_hil.hal import open_bridge  # type: ignore[attr-defined]
    except ImportError:
        raise NotAvailable("bridge support (piezo_hil.hal.open_bridge) is not available in this build") from None
    return open_bridge(url)


# --- argument parsing ---------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    """argparse, but a bad argument raises UsageError (one line) instead of printing usage."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see '{self.prog} --help')")


def _formatter(prog: str) -> argparse.HelpFormatter:
    return argparse.RawDescriptionHelpFormatter(prog, max_help_position=34)


def _exit_codes_epilog() -> str:
    return "exit codes:\n" + "\n".join(f"  {code:<4} {text}" for code, text in EXIT_CODES.items())


def _common_options() -> argparse.ArgumentParser:
    p = _Parser(add_help=False)
    g = p.add_argument_group("configuration")
    g.add_argument("-c", "--config", metavar="FILE", help="TOML configuration file (default: the thesis bench)")
    g.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one configuration key, e.g. --set controller.k=8000 (repeatable; "
                        "values are TOML: 8000, 1e10, true, [1, 3, 5], words)")
    g.add_argument("--bridge", metavar="URL", help="bridge URL: twin://, serial:///dev/ttyACM0, "
                                                   "socket://HOST:PORT, usb://VID:PID (sets bridge.url)")
    g.add_argument("--controller", choices=CONTROLLER_TYPES, help="controller type (sets controller.type)")
    g.add_argument("--mcap-dir", metavar="DIR", help="directory of the MCAP recordings (sets recording.mcap_dir)")
    g.add_argument("--no-mcap", action="store_true", help="do not write MCAP files (sets recording.mcap = false)")
    g.add_argument("--rerun", metavar="MODE[:TARGET]",
                   help="live Rerun view: off, spawn, connect[:URL], save:PATH (sets recording.rerun/_target)")
    o = p.add_argument_group("output and service")
    o.add_argument("--service", metavar="URL", help="run through a running `piezo-hil serve` at URL "
                                                   "(e.g. http://127.0.0.1:8765; 'auto': the one whose "
                                                   "service.json is in service.state_dir) instead of "
                                                   "opening the bridge")
    o.add_argument("--token-file", metavar="FILE", help="the service's token file (default: "
                                                       "<service.state_dir>/token, or $PIEZO_HIL_TOKEN)")
    o.add_argument("--client-name", metavar="NAME", default=f"{PROG}-{os.getpid()}",
                   help="name this client gives the service (shown in its status)")
    o.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    o.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    o.add_argument("--debug", action="store_true", help="print a traceback for internal errors")
    return p


def _trajectory_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("trajectory (shortcuts for trajectory.* keys)")
    g.add_argument("--trajectory", choices=TRAJECTORY_KINDS, help="trajectory kind")
    g.add_argument("--amplitude", type=float, metavar="UM", help="half the peak-to-peak span (µm)")
    g.add_argument("--frequency", type=float, metavar="HZ", help="fundamental frequency (Hz)")
    g.add_argument("--periods", type=int, metavar="N", help="number of periods")
    g.add_argument("--profile", choices=PROFILES, help="profile (a)–(f) of Table 3.2 (with --trajectory profile)")
    g.add_argument("--file", metavar="CSV", help="trajectory file, columns t_s, y_um (with --trajectory file)")


JOB_COMMANDS: dict[str, str] = {
    "init": "full-loop initialisation: ramp 0 V → init.top_v → init.bottom_v at init.rate_v_per_s, hold init.hold_s",
    "identify": "run the major loop and fit the extended Dahl hysteresis model (thesis §2.4)",
    "validate": "check the identified model on minor loops and reversal sequences (§2.5)",
    "feedforward": "open-loop tracking with the inverse hysteresis model (§2.6)",
    "track": "closed-loop tracking of the configured trajectory with the configured controller (ch. 3–4)",
    "run": "the main job end to end: connect, initialise, identify and track (twin:// by default)",
    "bench": "the benchmark suite: the thesis's controllers on the thesis's trajectories",
}


def build_parser() -> argparse.ArgumentParser:
    common = _common_options()
    p = _Parser(prog=PROG, formatter_class=_formatter,
                description="Hardware-in-the-loop control of a piezoelectric nanopositioning stage: "
                            "initialise, identify the hysteresis, track trajectories, on the emulated "
                            "twin (twin://, the default) or a bench bridge.",
                epilog=_exit_codes_epilog() + "\n\nRun 'piezo-hil COMMAND --help' for a command's options.")
    p.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name, help_ in JOB_COMMANDS.items():
        sp = sub.add_parser(name, parents=[common], help=help_, description=help_, formatter_class=_formatter,
                            epilog=_exit_codes_epilog())
        if name in ("track", "run", "feedforward", "bench"):
            _trajectory_options(sp)
        if name == "identify":
            sp.add_argument("--from", dest="loop_file", metavar="FILE",
                            help="fit a recorded loop instead of running it: a CSV with columns t_s, u_v, y_um, "
                                 "or an MCAP recorded by `piezo-hil identify` (no bridge is opened)")
        if name == "validate":
            sp.add_argument("--experiments", metavar="NAME,...",
                            help="only these §2.5 experiments: first-order-ascending, first-order-descending, "
                                 "decreasing-amplitude, minor-loops, unmatched (default: all)")
        if name == "bench":
            sp.add_argument("--rows", metavar="WORD,...", help="only the rows whose case or controller contains "
                                                             "one of these words (e.g. 'Table 3.1,PID'); separate "
                                                             "them with ';' when a word has a comma "
                                                             "(e.g. 'harmonics 1,3,5;PID')")
            sp.add_argument("--out", metavar="FILE.md", help="also write the table as markdown to FILE.md")
    r = sub.add_parser("report", parents=[common], formatter_class=_formatter, epilog=_exit_codes_epilog(),
                       help="tables and figures (L2[e], e_M, e_F) from recorded runs",
                       description="Compute the tracking indices and plots of recorded MCAP runs.")
    r.add_argument("inputs", nargs="+", metavar="MCAP", help="MCAP files or directories of them")
    r.add_argument("-o", "--out", metavar="DIR", default="report", help="output directory (default: report)")
    rp = sub.add_parser("replay", parents=[common], formatter_class=_formatter, epilog=_exit_codes_epilog(),
                        help="replay a recorded run into Rerun",
                        description="Send a recorded MCAP run to a Rerun viewer (see --rerun) or print it.")
    rp.add_argument("input", metavar="MCAP", help="the recorded run")
    rp.add_argument("--speed", type=float, default=0.0, metavar="X",
                    help="playback speed; 0 sends everything at once (default)")
    t = sub.add_parser("twin", formatter_class=_formatter, help="serve or inspect the emulated twin",
                       description="The emulated bridge + amplifier + stage + sensor.", epilog=_exit_codes_epilog())
    tsub = t.add_subparsers(dest="twin_command", metavar="ACTION", parser_class=_Parser)
    tsub.required = True
    ts = tsub.add_parser("serve", parents=[common], formatter_class=_formatter, epilog=_exit_codes_epilog(),
                         help="serve the emulated bridge firmware on a pty or a TCP port",
                         description="Serve the emulated bridge so that serial:// or socket:// URLs reach it.")
    where = ts.add_mutually_exclusive_group()
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal (prints its path)")
    where.add_argument("--tcp", type=int, metavar="PORT", help="serve on 127.0.0.1:PORT")
    ts.add_argument("--twin", default="p753_e501", metavar="NAME|FILE", help="twin parameters (default p753_e501)")
    ts.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    ts.add_argument("--realtime", action="store_true", help="tick on the wall clock instead of in lockstep")
    ti = tsub.add_parser("inspect", parents=[common], formatter_class=_formatter, epilog=_exit_codes_epilog(),
                         help="print the twin's parameters and a quick characterisation",
                         description="Print the twin's parameters and what it does at the thesis's test inputs.")
    ti.add_argument("--twin", default="p753_e501", metavar="NAME|FILE", help="twin parameters (default p753_e501)")
    s = sub.add_parser("serve", parents=[common], formatter_class=_formatter, epilog=_exit_codes_epilog(),
                       help="run the long-running controller service (HTTP/JSON on 127.0.0.1 with a token)",
                       description="Own one bridge and run jobs for one client at a time; see docs/service.md.")
    s.add_argument("--port", type=int, metavar="PORT", help="TCP port on 127.0.0.1 (sets service.port; 0: any)")
    s.add_argument("--state-dir", metavar="DIR", help="state, token and service.json directory "
                                                      "(sets service.state_dir)")
    s.add_argument("--lease-s", type=float, metavar="S", help="client lease time-out (sets service.lease_s)")
    c = sub.add_parser("config", parents=[common], formatter_class=_formatter, epilog=_exit_codes_epilog(),
                       help="print the effective configuration (file + overrides + defaults) as TOML",
                       description="Print the effective configuration; load it back with --config.")
    c.add_argument("--keys", action="store_true", help="list every key with its default and allowed values")
    c.add_argument("--no-comments", action="store_true", help="TOML without the explanatory comments")
    _trajectory_options(c)
    cl = sub.add_parser("client", formatter_class=_formatter, epilog=_exit_codes_epilog(),
                        help="talk to a running service: status, stop, live changes, events",
                        description="Talk to a running `piezo-hil serve` (see --service).")
    csub = cl.add_subparsers(dest="client_command", metavar="ACTION", parser_class=_Parser)
    csub.required = True
    for name, help_ in (("status", "what the service is doing"), ("state", "the stage state it keeps"),
                        ("jobs", "the jobs it can run"), ("stop", "stop the running job (disarms the stage)")):
        csub.add_parser(name, parents=[common], help=help_, description=help_, formatter_class=_formatter,
                        epilog=_exit_codes_epilog())
    cs = csub.add_parser("set", parents=[common], formatter_class=_formatter, epilog=_exit_codes_epilog(),
                         help="change gains or the trajectory of the running job, within the bounds",
                         description="Change controller.k/epsilon/d_max/gamma or trajectory.amplitude_um/"
                                     "frequency_hz/offset_um of the running job; refused outside "
                                     "controller.live_bounds and the stage travel.")
    cs.add_argument("changes", nargs="+", metavar="KEY=VALUE", help="e.g. controller.k=8000")
    ce = csub.add_parser("events", parents=[common], formatter_class=_formatter, epilog=_exit_codes_epilog(),
                         help="print the service's events", description="Print events (JSON lines).")
    ce.add_argument("--follow", "-f", action="store_true", help="keep waiting for new events (Ctrl-C ends)")
    ce.add_argument("--since", type=int, default=0, metavar="N", help="events after sequence number N")
    return p


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for text in args.overrides:
        key, value = parse_assignment(text)
        out[key] = value
    simple = {"bridge": "bridge.url", "controller": "controller.type", "mcap_dir": "recording.mcap_dir",
              "trajectory": "trajectory.kind", "amplitude": "trajectory.amplitude_um",
              "frequency": "trajectory.frequency_hz", "periods": "trajectory.periods",
              "profile": "trajectory.profile", "file": "trajectory.file", "port": "service.port",
              "state_dir": "service.state_dir", "lease_s": "service.lease_s"}
    for attr, key in simple.items():
        v = getattr(args, attr, None)
        if v is not None:
            out[key] = v
    if getattr(args, "no_mcap", False):
        out["recording.mcap"] = False
    if getattr(args, "rerun", None):
        mode, _sep, target = args.rerun.partition(":")
        if mode not in RERUN_MODES:
            raise UsageError(f"--rerun: {mode!r} is not a mode; allowed: off, spawn, connect[:URL], save:PATH")
        out["recording.rerun"] = mode
        if target:
            out["recording.rerun_target"] = target
    return out


# --- main -------------------------------------------------------------------------------------
def main(argv: Sequence[str] | None = None, *, registry: JobRegistry | None = None,
         bridge_factory: BridgeFactory | None = None, recorder_factory: RecorderFactory | None = None,
         stdout: TextIO | None = None, stderr: TextIO | None = None) -> int:
    """Run the command line; returns the exit code. The keyword arguments let tests and
    embedding code supply the jobs, the bridge and the recorder."""
    out = stdout if stdout is not None else sys.stdout
    err = stderr if stderr is not None else sys.stderr
    debug = "--debug" in (argv if argv is not None else sys.argv[1:])
    try:
        args = build_parser().parse_args(argv)
        app = _App(args, registry or default_registry(), bridge_factory or default_bridge_factory,
                   recorder_factory or default_recorder_factory, out, err)
        return app.dispatch()
    except SystemExit as exc:  # --help and --version exit 0 through argparse
        return int(exc.code or 0) if isinstance(exc.code, int) or exc.code is None else EXIT_USAGE
    except BrokenPipeError:  # the reader of our output went away (`piezo-hil config | head`): not an error
        _silence_stdout(out)
        return EXIT_OK
    except KeyboardInterrupt as exc:
        print(f"{PROG}: error: {'terminated' if isinstance(exc, Terminated) else 'interrupted'}", file=err)
        return exit_code_for(exc)
    except PiezoHilError as exc:
        print(f"{PROG}: error: {_one_line(str(exc))}", file=err)
        return exit_code_for(exc)
    except Exception as exc:  # noqa: BLE001 — a bug; one line unless --debug
        if debug:
            import traceback
            traceback.print_exc(file=err)
        print(f"{PROG}: error: internal error: {type(exc).__name__}: {_one_line(str(exc))} "
              "(rerun with --debug for a traceback)", file=err)
        return EXIT_INTERNAL


def _silence_stdout(out: TextIO) -> None:
    """Point a broken stdout at /dev/null, so that the interpreter's final flush stays quiet."""
    try:
        fd = out.fileno()
    except (AttributeError, OSError, ValueError):
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)


def _one_line(text: str) -> str:
    return " ".join(text.split())


class _App:
    def __init__(self, args: argparse.Namespace, registry: JobRegistry, bridge_factory: BridgeFactory,
                 recorder_factory: RecorderFactory, out: TextIO, err: TextIO) -> None:
        self.args, self.registry, self.bridge_factory = args, registry, bridge_factory
        self.recorder_factory, self.out, self.err = recorder_factory, out, err

    def dispatch(self) -> int:
        a = self.args
        cmd = a.command
        if cmd == "config":
            return self.cmd_config()
        if cmd == "serve":
            return self.cmd_serve()
        if cmd == "client":
            return self.cmd_client()
        if cmd == "twin":
            job = f"twin-{a.twin_command}"
            return self.run_job(job, {k: getattr(a, k) for k in ("pty", "tcp", "twin", "seed", "realtime")
                                      if hasattr(a, k)})
        if cmd == "report":
            return self.run_job("report", {"inputs": a.inputs, "out": a.out})
        if cmd == "replay":
            return self.run_job("replay", {"input": a.input, "speed": a.speed})
        if cmd == "identify":
            return self.run_job(cmd, {"file": a.loop_file} if a.loop_file else {})
        if cmd == "validate":
            return self.run_job(cmd, {"experiments": [e.strip() for e in a.experiments.split(",") if e.strip()]}
                                if a.experiments else {})
        if cmd == "bench":
            return self.run_job(cmd, {"rows": a.rows or "", "out": a.out})
        return self.run_job(cmd, {})

    # -- shared pieces --
    def config(self) -> Config:
        return load_config(self.args.config, _overrides(self.args), override_source="command line")

    def progress(self) -> Any:
        return NullProgress() if self.args.quiet else TerminalProgress(self.err)

    def print_result(self, outcome: Mapping[str, Any]) -> None:
        if self.args.json:
            print(json.dumps(outcome, indent=2, default=str), file=self.out)
            return
        print(f"{outcome['name']}: {outcome['status']}", file=self.out)
        for step, res in (outcome.get("results") or {}).items():
            for k, v in (res or {}).items():
                if isinstance(v, str) and "\n" in v:
                    print(f"  {step}.{k}:\n{v}", file=self.out)
                elif isinstance(v, (int, float, str, bool)) or v is None:
                    print(f"  {step}.{k} = {v}", file=self.out)
        for r in outcome.get("recordings") or []:
            if isinstance(r, dict) and r.get("path"):
                lost = f", {r['lost']} lost" if r.get("lost") else ""
                print(f"  recording: {r['path']} ({r.get('name', '')}: {r.get('samples', 0)} samples{lost})",
                      file=self.out)
            elif isinstance(r, dict) and not r.get("path") and not r.get("samples"):
                continue
            else:
                print(f"  recording: {r}", file=self.out)

    # -- commands --
    def cmd_config(self) -> int:
        if self.args.keys:
            for key, default, desc in describe_keys():
                print(f"{key:<40} {default:<24} {desc}", file=self.out)
            return EXIT_OK
        cfg = self.config()
        self.out.write(config_to_toml(cfg, comments=not self.args.no_comments))
        return EXIT_OK

    def run_job(self, name: str, job_args: dict[str, Any]) -> int:
        if self.args.service:
            return self.client_job(name, job_args)
        cfg = self.config()
        specs = self.registry.resolve(name)       # NotAvailable before anything is opened
        bridge = None
        if any(s.needs_bridge for s in specs) and not (name == "identify" and job_args.get("file")):
            bridge = self.bridge_factory(cfg.bridge.url, cfg)
        old = _install_sigterm()
        try:
            outcome = run_job(self.registry, name, config=cfg, bridge=bridge, progress=self.progress(),
                              args=job_args, recorder_factory=self.recorder_factory)
        finally:
            _restore_sigterm(old)
            if bridge is not None:
                disarm_quietly(bridge, lambda m: print(f"{PROG}: warning: {m}", file=self.err))
                try:
                    bridge.close()
                except Exception as exc:  # noqa: BLE001 — report, but keep the job's own outcome
                    print(f"{PROG}: warning: closing the bridge failed: {exc}", file=self.err)
        return self.finish(outcome.as_dict(), outcome.exc)

    def finish(self, outcome: Mapping[str, Any], exc: BaseException | None) -> int:
        if outcome["status"] == "ok":
            self.print_result(outcome)
            return EXIT_OK
        if self.args.json:
            self.print_result(outcome)
        code = exit_code_for(exc) if exc is not None else _CODE_BY_NAME.get(outcome.get("error_type") or "",
                                                                           EXIT_INTERNAL)
        print(f"{PROG}: error: {_one_line(outcome.get('error') or outcome['status'])}", file=self.err)
        return code

    def cmd_serve(self) -> int:
        from piezo_hil.service.runner import serve_forever
        cfg = self.config()
        return serve_forever(cfg, config_path=self.args.config, overrides=_overrides(self.args),
                             bridge_factory=self.bridge_factory, registry=self.registry,
                             recorder_factory=self.recorder_factory, err=self.err)

    def client(self) -> Any:
        from piezo_hil.service.client import ServiceClient, discover_url, read_token
        a = self.args
        if not a.service:
            raise UsageError("client commands need --service URL (the address `piezo-hil serve` printed)")
        if a.config:
            raise UsageError("--config is read by the service, not the client; use --set KEY=VALUE instead")
        state_dir = str(_overrides(a).get("service.state_dir", load_config().service.state_dir))
        url = a.service
        if url == "auto":
            url = discover_url(state_dir)
        token = read_token(a.token_file, state_dir)
        return ServiceClient(url, token, client_name=a.client_name)

    def client_job(self, name: str, job_args: dict[str, Any]) -> int:
        from piezo_hil.service.client import follow_job
        client = self.client()
        overrides = _overrides(self.args)
        old = _install_sigterm()
        try:
            outcome = follow_job(client, name, overrides, job_args, self.progress())
        finally:
            _restore_sigterm(old)
        return self.finish(outcome, None)

    def cmd_client(self) -> int:
        a = self.args
        client = self.client()
        cmd = a.client_command
        if cmd in ("status", "state", "jobs"):
            print(json.dumps(getattr(client, cmd)(), indent=2), file=self.out)
            return EXIT_OK
        if cmd == "stop":
            print(json.dumps(client.stop(), indent=2), file=self.out)
            return EXIT_OK
        if cmd == "set":
            changes = dict(parse_assignment(t) for t in a.changes)
            with client.leased():
                print(json.dumps(client.live(changes), indent=2), file=self.out)
            return EXIT_OK
        if cmd == "events":
            since = a.since
            while True:
                events, since = client.events(since, timeout_s=5.0 if a.follow else 0.0)
                for e in events:
                    print(json.dumps(e), file=self.out, flush=True)
                if not a.follow:
                    return EXIT_OK
        raise UsageError(f"unknown client action {cmd!r}")  # argparse prevents this


def _install_sigterm() -> Any:
    """In the main thread, SIGTERM raises Terminated so the running job stops and disarms."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(_signum: int, _frame: Any) -> None:
        raise Terminated()

    return signal.signal(signal.SIGTERM, handler)


def _restore_sigterm(old: Any) -> None:
    if old is not None:
        signal.signal(signal.SIGTERM, old)


__all__ = ["main", "build_parser", "exit_code_for", "EXIT_CODES", "default_bridge_factory"]
