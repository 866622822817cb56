"""A Python worker of an hdca-farm run: ``python -m hdca_farm.worker --run RUN [--env ID]``.

RUN is the run directory a live supervisor writes (its ``live.json`` names the run's iceoryx2
namespace) or the namespace id itself. The worker reads the run's ``farm.json`` (task, policy
shape, free slots), claims a free external slot (an inbox admits one subscriber, so a second
claim of the same slot fails and the worker tries the next), says hello, and serves jobs until
the supervisor says stop or goes away. The supervisor checks the hello (protocol, task, sizes)
and refuses a mismatched worker with a message; this worker then prints it and exits with 2.

An exception inside the environment is sent to the supervisor with its traceback (the job goes
to another worker); so is an observation the rollout refuses (not finite, or beyond
``rollout.OBS_LIMIT``), in one line naming it. A killed worker's jobs are re-queued by the
supervisor. A run id that is not eight lowercase hex digits is refused (exit 2).
"""

import argparse
import ctypes
import json
import os
import re
import signal
import sys
import traceback
from typing import Optional

import numpy as np

from . import proto
from .draws import dense_noise
from .envs import describe, make, task_kwargs
from .policy import Policy, RunningStats
from .rollout import ObservationRefused, native_reset, run_episode


class Refused(Exception):
    pass


# A run id as the supervisor makes it (crates/hdca-farm/src/pool/namespace.rs, new_run_id: a u32
# written `{:08x}`): eight lowercase hex digits. Anything else is refused before it is joined to a
# path, so that no id ("../..", "/elsewhere") can lead outside this user's namespace folder to
# another run description, and to the environment module that one names.
RUN_ID = re.compile(r"[0-9a-f]{8}")


class BadRunId(Exception):
    """A run id that is not one (the worker says so in one line and exits with 2)."""


def check_run_id(run_id, source: str) -> str:
    """``run_id`` when it is a run id, else BadRunId naming ``source`` and the rule."""
    if not isinstance(run_id, str) or RUN_ID.fullmatch(run_id) is None:
        raise BadRunId(
            f"{source} {run_id!r} is not a run id (a run id is 8 lowercase hex digits, e.g. 3f2a9c01, "
            "as the supervisor writes it in the run's live.json)"
        )
    return run_id


def log(msg: str) -> None:
    # One write with its newline: unbuffered (PYTHONUNBUFFERED), print() writes the text and the
    # newline separately, and two workers stopping together then share a line.
    sys.stderr.write(f"hdca_farm.worker[{os.getpid()}]: {msg}\n")
    sys.stderr.flush()


def other_user(path: str) -> Optional[str]:
    """A sentence for a path that belongs to another user (None when it is ours or missing)."""
    try:
        uid = os.stat(path).st_uid
    except OSError:
        return None
    if uid == os.geteuid():
        return None
    return (
        f"{path} belongs to uid {uid}, and this worker runs as uid {os.geteuid()}: "
        "a worker must run as the same user as the run's supervisor"
    )


def resolve_run_id(run: str) -> str:
    live = os.path.join(run, "live.json")
    if os.path.isfile(live):
        try:
            with open(live) as f:
                doc = json.load(f)
        except PermissionError:
            raise SystemExit(other_user(live) or f"{live}: permission denied") from None
        if not isinstance(doc, dict) or "run_id" not in doc:
            raise SystemExit(f"{live} names no farm (was the run started with `start`?)")
        return check_run_id(doc["run_id"], f"{live} names run")
    if RUN_ID.fullmatch(run) and os.path.isfile(os.path.join(proto.namespace_dir(run), "farm.json")):
        return run
    if os.path.isdir(run) and other_user(run):
        raise SystemExit(other_user(run))
    if not os.path.exists(run) and not RUN_ID.fullmatch(run):
        raise BadRunId(
            f"{run}: no live run there (no such run directory), and --run {run!r} is not a run id either "
            "(8 lowercase hex digits, as in the run's live.json)"
        )
    raise SystemExit(
        f"{run}: no live run there (no live.json, and no farm namespace {proto.namespace_dir(run)}); "
        "start the supervisor first, e.g. scripts/hdca-farm start --env ... --external 1"
    )


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


# What a Python worker can be told to do wrong (the grammar is crates/hdca-farm/src/faults.rs).
# `nanstats` (Python workers only) sends the job's observation statistics with a NaN mean.
PYTHON_KINDS = ("raise", "kill", "nan", "exit", "hang", "nanstats")


def parse_faults(spec: str) -> list[tuple[str, tuple]]:
    """Test-only faults, ``HDCA_FARM_FAULT=KIND@SELECTOR,...``, in the grammar of the Rust
    workers (crates/hdca-farm/src/faults.rs; tests/data/fault_rules.json checks both parsers
    agree): selectors ``job=N``, ``nth=K`` (the K-th job of this process, from 0),
    ``iter=I:req=R`` and ``start``. -> a list of (kind, selector) with selector ``("job", N)``,
    ``("nth", K)``, ``("iter", I, R)`` or ``("start",)``. Raises ValueError naming a bad rule."""
    rules = []
    for rule in (r.strip() for r in spec.split(",")):
        if not rule:
            continue
        kind, at, sel = rule.partition("@")
        if not at:
            raise ValueError(f"HDCA_FARM_FAULT rule {rule!r}: expected KIND@SELECTOR")
        if not kind or not (kind.isascii() and kind.isalpha() and kind.islower()):
            raise ValueError(f"HDCA_FARM_FAULT rule {rule!r}: the kind must be a lowercase word")

        def num(s, limit=2**64 - 1, rule=rule):
            if not s.isdigit() or int(s) > limit:
                raise ValueError(f"HDCA_FARM_FAULT rule {rule!r}: {s!r} is not a number")
            return int(s)

        if sel == "start":
            rules.append((kind, ("start",)))
        elif sel.startswith("job="):
            rules.append((kind, ("job", num(sel[4:]))))
        elif sel.startswith("nth="):
            rules.append((kind, ("nth", num(sel[4:]))))
        elif sel.startswith("iter=") and ":req=" in sel:
            i, r = sel[5:].split(":req=", 1)
            rules.append((kind, ("iter", num(i), num(r, 2**32 - 1))))
        else:
            raise ValueError(f"HDCA_FARM_FAULT rule {rule!r}: the selector must be job=N, nth=K, iter=I:req=R or start")
    return rules


def fault_rules() -> list[tuple[str, tuple]]:
    """The rules for this worker; a rule it cannot carry out stops it with a message."""
    try:
        rules = parse_faults(os.environ.get("HDCA_FARM_FAULT", ""))
    except ValueError as e:
        raise SystemExit(str(e)) from None
    for kind, _ in rules:
        if kind not in PYTHON_KINDS:
            raise SystemExit(f"HDCA_FARM_FAULT kind {kind!r} is not one a Python worker can inject (it can: {', '.join(PYTHON_KINDS)})")
    return rules


def fault_for(rules: list[tuple[str, tuple]], job: int, nth: int, iteration: int, request: int) -> Optional[str]:
    """The kind of the first rule that fires for this job, or None."""
    for kind, sel in rules:
        if (sel[0] == "job" and sel[1] == job) or (sel[0] == "nth" and sel[1] == nth) or (
            sel[0] == "iter" and (sel[1], sel[2]) == (iteration, request)
        ):
            return kind
    return None


class Worker:
    def __init__(self, args):
        import iceoryx2 as iox2

        self.iox2 = iox2
        problem = proto.check_iox_root()
        if problem:
            raise SystemExit(f"cannot attach: {problem}")
        self.run_id = args.run_id if args.run_id is not None else resolve_run_id(args.run)
        farm_path = os.path.join(proto.namespace_dir(self.run_id), "farm.json")
        try:
            with open(farm_path) as f:
                self.farm = json.load(f)
        except FileNotFoundError:
            raise SystemExit(f"{farm_path} not found: the run's supervisor is not running") from None
        farm = self.farm
        if farm.get("protocol") != proto.PROTOCOL_VERSION:
            # Checked before opening any service: another layout would fail there less clearly.
            raise SystemExit(
                f"run {self.run_id} speaks hdca-farm protocol {farm.get('protocol')}, this worker {proto.PROTOCOL_VERSION}: "
                "use the python/ package of the same hdca-farm checkout"
            )
        # The task this worker runs; a different --env is allowed here and refused by the
        # supervisor's handshake (with a message), so mistakes are caught on both sides.
        self.env_id = args.env or farm["env"]
        self.task_name = farm["task"] if self.env_id == farm["env"] else "gym:" + self.env_id
        # The run's own native task takes the run's [task] arguments (those differing from
        # Gymnasium's defaults), so that it simulates what the Rust workers simulate.
        self.env_kwargs = task_kwargs(farm.get("task_kwargs")) if self.env_id == farm["env"] else {}
        self.env = make(self.env_id, self.env_kwargs)
        d = describe(self.env)
        self.obs_dim, self.act_dim = d["obs_dim"], d["act_dim"]
        self.max_steps = int(farm.get("max_steps") or d["max_steps"] or 1000)
        self.policy = None
        if d["obs_dim"] == farm["obs_dim"] and d["act_dim"] == farm["act_dim"]:
            # Bitwise mode where Rust workers may share the run (native tasks).
            exact = bool(farm.get("bitwise", False))
            self.policy = Policy(farm["arch"], d["obs_dim"], d["act_dim"], farm["act_low"], farm["act_high"], exact)
        # The run's own task: its reset noise comes with the run description (Rust's facts).
        self.reset = native_reset(farm.get("reset") if self.env_id == farm["env"] else None)
        self.n_params = self.policy.num_params() if self.policy else 0
        self.faults = fault_rules()
        self.jobs_seen = 0
        self.jobs_done = 0

        iox2.set_log_level(iox2.LogLevel.Error)
        cfg = proto.run_config(iox2, self.run_id)
        # The supervisor made the run's global management segment owner-only; were it missing,
        # iceoryx2 would create it here open to everybody (crates/hdca-proto/src/shm.rs).
        problem = proto.check_global_segment(self.run_id)
        if problem:
            raise SystemExit(f"cannot attach: {problem}")
        self.node = iox2.NodeBuilder.new().config(cfg).create(iox2.ServiceType.Ipc)
        # A dead earlier worker may still hold a slot's subscriber until someone cleans up.
        self.node.try_cleanup_dead_nodes()
        results = iox2.ServiceName.new(proto.RESULTS_SERVICE)
        self.results = (
            self.node.service_builder(results)
            .publish_subscribe(iox2.Slice[ctypes.c_uint64])
            .user_header(proto.OutHeader)
            .open()
        )
        self.results_ev = self.node.service_builder(results).event().open()
        self.publisher = (
            self.results.publisher_builder()
            .initial_max_slice_len(64)
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .create()
        )
        self.notifier = self.results_ev.notifier_builder().default_event_id(iox2.EventId.new(proto.EVENT_RESULT)).create()
        self.slot = self.claim(args.slot)
        # Before the hello: this user's files of the run are private, and every one this worker
        # maps is this user's (a connection another user created first would be shared with them).
        problem = proto.check_own_files(self.run_id) or proto.check_mapped_files(self.run_id)
        if problem:
            raise SystemExit(f"cannot attach: {problem}")

    def claim(self, slot):
        iox2 = self.iox2
        candidates = [slot] if slot is not None else self.farm["external_slots"]
        for s in candidates:
            name = iox2.ServiceName.new(proto.inbox_service(s))
            try:
                inbox = (
                    self.node.service_builder(name)
                    .publish_subscribe(iox2.Slice[ctypes.c_uint64])
                    .user_header(proto.InHeader)
                    .open()
                )
                sub = inbox.subscriber_builder().create()
            except Exception:  # noqa: BLE001 - taken (one subscriber per inbox) or gone: try the next
                continue
            try:
                listener = self.node.service_builder(name).event().open().listener_builder().create()
            except Exception:  # noqa: BLE001
                sub.delete()
                continue
            self.inbox, self.sub, self.listener = inbox, sub, listener
            return s
        raise SystemExit(
            f"no free worker slot in run {self.run_id}: slots {candidates} are all taken "
            "(start the supervisor with a larger --external)"
        )

    # ---- sending ----

    def base_header(self, kind):
        return proto.OutHeader(
            protocol=proto.PROTOCOL_VERSION,
            kind=kind,
            worker=self.slot,
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            n_params=self.n_params,
            task=proto.task_code(self.task_name),
            pid=os.getpid(),
        )

    def send(self, header, words):
        words = np.ascontiguousarray(words, dtype=np.uint64)
        sample = self.publisher.loan_slice_uninit(len(words))
        # Copy into the loaned header (assigning a ctypes pointer's .contents would not).
        ctypes.memmove(sample.user_header_ptr, ctypes.byref(header), ctypes.sizeof(header))
        if len(words):
            ctypes.memmove(sample.payload_ptr, words.ctypes.data, words.nbytes)
        sample = sample.assume_init()
        sample.send()
        self.notifier.notify()

    def send_error(self, job_id, msg):
        n, w = proto.encode_text(msg)
        h = self.base_header(proto.MSG_ERROR)
        h.job_id, h.n_rollouts = job_id, n
        self.send(h, w)

    # ---- receiving ----

    def receive(self):
        """-> (header copy, payload words copy) or None. Samples are copied out and released at
        once: holding them raises ExceedsMaxBorrows, and Slice.len() counts bytes (iceoryx2
        bug #1533), so the element count comes from the header."""
        sample = self.sub.receive()
        if sample is None:
            return None
        try:
            h = proto.InHeader.from_buffer_copy(sample.user_header().contents)
            n = sample.header.number_of_elements
            words = np.ctypeslib.as_array((ctypes.c_uint64 * n).from_address(sample.payload_ptr)).copy() if n else np.zeros(0, np.uint64)
        finally:
            sample.delete()
        return h, words

    # ---- work ----

    def evaluate(self, h, words, params, norm):
        block, deltas, seeds, dense = proto.decode_job(h, words, self.n_params)
        saved = params[block].copy()
        params[block] += deltas
        try:
            if dense is not None:
                # ARS/ES/GLD: the whole vector moves by noise regenerated from its seed.
                views = self.policy.views(params + dense_noise(*dense, params.size))
            else:
                views = self.policy.views(params)
            fault = fault_for(self.faults, h.job_id, self.jobs_seen - 1, h.iteration, h.request)
            stats = RunningStats(self.obs_dim) if h.obs_dim else None
            returns, steps = [], []
            for seed in seeds:
                one = RunningStats(self.obs_dim) if stats is not None else None
                ret, n = run_episode(
                    self.env, self.policy, views, norm, seed, stats=one, max_steps=self.max_steps, fault=fault, reset=self.reset
                )
                if stats is not None:
                    stats.merge(one)
                returns.append(ret)
                steps.append(n)
        finally:
            params[block] = saved  # restore exactly (saved values, not a subtraction)
        if fault == "nan":
            returns[0] = float("nan")
        if fault == "nanstats" and stats is not None:
            stats.mean[0] = float("nan")
        out = self.base_header(proto.MSG_RESULT)
        out.n_rollouts, out.job_id, out.iteration, out.version = len(returns), h.job_id, h.iteration, h.version
        out.obs_dim = self.obs_dim if stats is not None else 0
        st = (stats.count, stats.mean, stats.m2) if stats is not None else None
        self.send(out, proto.encode_result(returns, steps, st))
        self.jobs_done += 1

    def serve(self):
        iox2 = self.iox2
        for kind, sel in self.faults:
            if sel == ("start",):  # before the handshake, as a worker that cannot start
                log(f"fault injector firing: {kind}@start")
                if kind == "kill":
                    os.kill(os.getpid(), signal.SIGKILL)
                elif kind == "hang":
                    while True:
                        signal.pause()
                elif kind == "raise":
                    raise RuntimeError("injected fault: raised before the handshake")
                os._exit(3)
        self.send(self.base_header(proto.MSG_HELLO), [])
        log(f"claimed slot {self.slot} of run {self.run_id} ({self.task_name}); hello sent")
        waitset = iox2.WaitSetBuilder.new().create(iox2.ServiceType.Ipc)
        _guard = waitset.attach_notification(self.listener)  # kept alive: dropping it detaches
        owner = self.farm.get("supervisor_pid")
        params, norm, version = None, None, None
        while True:
            _, result = waitset.wait_and_process_with_timeout(iox2.Duration.from_secs(1))
            # Interrupt is any EINTR (SIGCONT after Ctrl-Z, SIGWINCH...): go on. Ctrl-C raises
            # KeyboardInterrupt at the next bytecode; SIGTERM shows as a termination request.
            if result == iox2.WaitSetRunResult.TerminationRequest:
                return 0
            self.listener.try_wait()
            while (msg := self.receive()) is not None:
                h, words = msg
                if h.protocol != proto.PROTOCOL_VERSION:
                    self.send_error(h.job_id, f"protocol mismatch: worker speaks {proto.PROTOCOL_VERSION}, message has {h.protocol}")
                    continue
                if h.kind == proto.MSG_REFUSE:
                    raise Refused(proto.decode_text(h.n_seeds, words))
                if h.kind == proto.MSG_SHUTDOWN:
                    log(f"shut down by the supervisor after {self.jobs_done} jobs")
                    return 0
                if h.kind == proto.MSG_POLICY:
                    p, norm = proto.decode_policy(h, words)
                    if p.size != self.n_params:
                        raise Refused(f"policy of {p.size} parameters, expected {self.n_params}")
                    params, version = p, h.version
                elif h.kind == proto.MSG_JOB:
                    if version != h.version:
                        raise Refused(f"job {h.job_id} needs policy version {h.version}, the worker holds {version}")
                    self.jobs_seen += 1
                    fault = fault_for(self.faults, h.job_id, self.jobs_seen - 1, h.iteration, h.request)
                    if fault == "kill":
                        os.kill(os.getpid(), signal.SIGKILL)
                    elif fault == "exit":
                        os._exit(3)
                    elif fault == "hang":
                        while True:
                            signal.pause()
                    try:
                        self.evaluate(h, words, params, norm)
                    except Refused:
                        raise
                    except ObservationRefused as e:
                        # Not the env's crash: its episode gave an observation the statistics must
                        # not see. The job fails here (the supervisor logs it and redoes it
                        # elsewhere, a failed evaluation after its attempts); the env stays.
                        self.send_error(h.job_id, f"job {h.job_id} (iteration {h.iteration}, request {h.request}): {e}")
                    except Exception:  # noqa: BLE001 - the env failed: report, rebuild, go on
                        tb = traceback.format_exc()
                        log(f"job {h.job_id} failed:\n{tb}")
                        self.send_error(h.job_id, f"job {h.job_id} raised in the environment:\n{tb}")
                        self.env.close()
                        self.env = make(self.env_id, self.env_kwargs)
                else:
                    raise Refused(f"unknown message kind {h.kind}")
            if owner and not pid_alive(owner):
                log(f"the supervisor is gone; exiting after {self.jobs_done} jobs")
                return 0


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m hdca_farm.worker", description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", help="run directory of a live supervisor (or its namespace id)")
    ap.add_argument("--env", help="environment to run (default: the run's); a Gymnasium id or module:Class")
    ap.add_argument("--run-id", help=argparse.SUPPRESS)  # set by a supervisor that spawns us
    ap.add_argument("--slot", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if not args.run and args.run_id is None:
        ap.error("--run RUN is required")
    try:
        if args.run_id is not None:
            check_run_id(args.run_id, "--run-id")
        w = Worker(args)
        return w.serve()
    except BadRunId as e:
        log(str(e))
        return 2
    except Refused as e:
        log(f"refused: {e}")
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
