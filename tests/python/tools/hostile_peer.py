"""A hostile local peer of a live hdca-farm run, for the hostile-peer tests
(crates/hdca-cli/tests/it/hostile.rs): ``python hostile_peer.py RUN_DIR VICTIM_PID``.

It joins the run's iceoryx2 namespace as any process of the same user can, and until the
supervisor exits it keeps sending, on the results service:
- results naming every slot, for job ids the workers really hold (0, 1, 2, ... are handed out in
  order) and for ones nobody holds;
- hellos naming every slot, claiming the victim's pid (a process the supervisor must never kill);
- errors, unknown message kinds, another protocol version, slots the run does not have;
- a flood of all of these, with wake-ups on the results event.
It also tries to publish into every worker's inbox and to notify its event (both must be refused:
an inbox admits only the supervisor). With ``--claim`` it first holds a free external slot, as
a worker would, and says hello there in the victim's name, then never answers. With
``--forge-sender`` every other message also carries the victim's pid in the sample header that
iceoryx2 itself writes (its sender's node id, in shared memory the sender can write): the
header then names the victim as the sender, as its claimed pid does. It prints one JSON line of
what it managed to do.
"""

import ctypes
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "..", "python"))

from hdca_farm import proto  # noqa: E402


def main():
    import iceoryx2 as iox2

    run_dir, victim = sys.argv[1], int(sys.argv[2])
    # --claim: first take the first free external slot, as a worker would (its inbox's one
    # subscriber), and say hello there in the victim's name; then never answer. A supervisor that
    # believed the hello would send jobs there and, at the job deadline, SIGKILL the victim.
    claim = "--claim" in sys.argv[3:] or "--claim-only" in sys.argv[3:]
    flood = "--claim-only" not in sys.argv[3:]  # --claim-only: the hello and nothing else
    forge_sender = "--forge-sender" in sys.argv[3:]
    with open(os.path.join(run_dir, "live.json")) as f:
        live = json.load(f)
    run_id, sup_pid = live["run_id"], int(live["supervisor_pid"])
    with open(os.path.join(proto.namespace_dir(run_id), "farm.json")) as f:
        farm = json.load(f)
    iox2.set_log_level(iox2.LogLevel.Fatal)
    node = iox2.NodeBuilder.new().config(proto.run_config(iox2, run_id)).create(iox2.ServiceType.Ipc)
    name = iox2.ServiceName.new(proto.RESULTS_SERVICE)
    results = node.service_builder(name).publish_subscribe(iox2.Slice[ctypes.c_uint64]).user_header(proto.OutHeader).open()
    event = node.service_builder(name).event().open()
    pub = results.publisher_builder().initial_max_slice_len(64).allocation_strategy(iox2.AllocationStrategy.PowerOfTwo).create()
    notifier = event.notifier_builder().default_event_id(iox2.EventId.new(proto.EVENT_RESULT)).create()
    # Spawned slots come first, then the external ones; the last ones do not exist.
    slots = list(range(max(farm["external_slots"], default=1) + 3))
    held = None
    if claim:
        for s in farm["external_slots"]:
            inbox = iox2.ServiceName.new(proto.inbox_service(s))
            try:
                svc = node.service_builder(inbox).publish_subscribe(iox2.Slice[ctypes.c_uint64]).user_header(proto.InHeader).open()
                held = (s, svc.subscriber_builder().create())
                break
            except Exception:  # noqa: BLE001 - a hostile peer takes whatever the run refuses
                continue
    refused_inboxes = 0
    for s in [s for s in slots if held is None or s != held[0]]:
        inbox = iox2.ServiceName.new(proto.inbox_service(s))
        try:
            svc = node.service_builder(inbox).publish_subscribe(iox2.Slice[ctypes.c_uint64]).user_header(proto.InHeader).open()
            svc.publisher_builder().create()
        except Exception:  # noqa: BLE001 - a hostile peer takes whatever the run refuses
            refused_inboxes += 1
        try:
            node.service_builder(inbox).event().open().notifier_builder().create().notify()
        except Exception:  # noqa: BLE001 - a hostile peer takes whatever the run refuses
            pass

    # A hello that passes the handshake's checks: the run's own sizes.
    o, a, arch = farm["obs_dim"], farm["act_dim"], farm["arch"]
    if arch["kind"] == "linear":
        n_params = a * o + (a if arch.get("bias") else 0)
    else:
        n_params = arch["hidden"] * (o + a + 1) + a

    forged = 0

    def forge(sample):
        """Rewrite the pid in the sample's header (iceoryx2's node id of the sender: seconds,
        nanoseconds, pid, counter as u32s) to the victim's. The header sits before the user
        header in the sample's chunk; found by its bytes, which this node's id gives."""
        nonlocal forged
        own = sample.header.node_id.value.to_bytes(16, "little")
        span = 512
        start = sample.user_header_ptr - span
        at = ctypes.string_at(start, span).rfind(own)
        if at < 0:
            return
        ctypes.memmove(start + at + 8, ctypes.byref(ctypes.c_uint32(victim)), 4)
        forged += sample.header.node_id.pid(iox2.ServiceType.Ipc) == victim

    def send(kind, slot, job=0, protocol=proto.PROTOCOL_VERSION, pid=None, iteration=0, words=(), forge_it=False):
        h = proto.OutHeader()
        h.protocol, h.kind, h.worker, h.job_id, h.iteration = protocol, kind, slot, job, iteration
        h.obs_dim, h.act_dim, h.n_params = farm["obs_dim"], farm["act_dim"], n_params
        h.task = proto.task_code(farm["task"])
        h.pid = pid if pid is not None else os.getpid()
        h.n_rollouts = len(words) // 2
        w = (ctypes.c_uint64 * max(len(words), 1))(*words)
        try:
            sample = pub.loan_slice_uninit(len(words))
            if forge_it:
                forge(sample)
            ctypes.memmove(sample.user_header_ptr, ctypes.byref(h), ctypes.sizeof(h))
            if words:
                ctypes.memmove(sample.payload_ptr, w, 8 * len(words))
            sample.assume_init().send()
            notifier.notify()
            return 1
        except Exception:  # noqa: BLE001 - a hostile peer takes whatever the run refuses
            return 0  # a full queue: the supervisor is busy; try again later

    sent = 0
    job = 0
    if held is not None:
        sent += send(proto.MSG_HELLO, held[0], pid=victim)
        if forge_sender:
            # Header and claim agree now: only the slot's holder (this process, as iceoryx2's
            # records say) tells the hello is not the victim's.
            sent += send(proto.MSG_HELLO, held[0], pid=victim, forge_it=True)
    start = time.monotonic()
    while not flood and _alive(sup_pid) and time.monotonic() - start < 120:
        time.sleep(0.05)
    while flood and _alive(sup_pid) and time.monotonic() - start < 120:
        for s in slots:
            f = forge_sender and (job + s) % 2 == 1
            # A plausible result (finite returns, one rollout) for a job a worker may hold now.
            sent += send(proto.MSG_RESULT, s, job=job, words=[0x4059000000000000, 100], forge_it=f)
            sent += send(proto.MSG_RESULT, s, job=10**9 + job, forge_it=f)
            sent += send(proto.MSG_HELLO, s, pid=victim, forge_it=f)
            sent += send(proto.MSG_ERROR, s, job=job, forge_it=f)
            sent += send(77, s, forge_it=f)
            sent += send(proto.MSG_RESULT, s, protocol=proto.PROTOCOL_VERSION + 1, forge_it=f)
        job = (job + 1) % 400
        if job % 50 == 0:
            time.sleep(0.01)
    inboxes = len(slots) - (held is not None)
    report = {"sent": sent, "refused_inboxes": refused_inboxes, "inboxes": inboxes, "claimed": held and held[0],
              "forged": forged}
    print(json.dumps(report), flush=True)


def _alive(pid):
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False


if __name__ == "__main__":
    main()
