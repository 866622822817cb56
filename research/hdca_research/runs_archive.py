"""The run archive: finished study and reproduction runs kept in git, one text file per plan, so
that a long study or reproduction resumes on the next checkout instead of starting over.

`runs/` is git-ignored (checkpoints, TensorBoard logs, curves: megabytes per run) and does not
survive a new checkout. When a run under `runs/` finishes, scripts/study and scripts/reproduce
save what the reports read of it into its plan's archive file: the runs below runs/study/PLAN/
go to research/archive/study/PLAN.jsonl, those below runs/NAME/ (scripts/reproduce: NAME =
reproduction) to research/archive/NAME.jsonl. Before they plan their runs they restore every
archived run whose folder is missing from `runs/`, as the folder it was saved from. A restored run
is finished, so it is skipped and reported exactly as if it had run here. The format is
described in research/README.md.

    python -m hdca_research.runs_archive save [--missing] PATH...   # a run folder or a file below runs/
    python -m hdca_research.runs_archive park RUN...                # an unfinished run, to resume later
    python -m hdca_research.runs_archive restore PATH...            # a folder below runs/ (its subtree)
    python -m hdca_research.runs_archive pack OLD_DIR               # convert a format-1 archive (docs/runs)

(with research/ on PYTHONPATH). `save --missing` saves a run only when the archive lacks it or
lacks one of its files (a new eval-100.json), and a file only when the archive lacks it.

What a run keeps (everything the reports read, nothing they do not):
- status.json, config.toml, policy.json (the final policy), eval-100.json and reused.json (a study
  run copied from another plan's, or extended from its smaller budget), each as its exact text;
- metrics.jsonl cut down to METRIC_KEYS, one row of values per iteration (restored as one JSON
  object per iteration with only those keys, nulls left out);
- when it was saved and from which commit of this repository.
Any other file below runs/ (a study's overlay.toml, reproduce's commands/ and overlays/) is kept
as its exact text. Stdlib only (scripts/reproduce runs it with the system python3).

A run longer than a session (a machine's session ends what it started) is **parked** instead:
its files as they are, its whole metrics.jsonl and its newest checkpoint, so that the next
checkout restores it unfinished and the study or reproduction resumes it from that checkpoint
(bit for bit, as any resume). When it finishes there, saving it replaces the parked entry.
"""

import argparse
import contextlib
import datetime
import fcntl
import json
import os
import pathlib
import shutil
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
RUNS = ROOT / "runs"
ARCHIVE = ROOT / "research" / "archive"
FORMAT = 2
RUN_FILES = ("status.json", "config.toml", "policy.json", "eval-100.json", "reused.json")
# The metrics.jsonl keys the reports read: study.py (curves, best mean - std, accept-then-regress),
# reproduce_report.py (curves, the iteration of the verified stop, the wall time of a run whose
# status lacks it) and population_reading.py (the current mean at a selection point). The sparse
# ones last: a row leaves out its trailing nulls.
METRIC_KEYS = ("iteration", "env_steps", "elapsed_s", "mean", "mean_minus_std", "accepted", "best_mean", "verified")
DROPPED = ("checkpoints, TensorBoard logs, curve.png, best.json, run.log, live.json, lock, "
           "the metrics keys other than metrics_keys")


class ArchiveError(Exception):
    pass


# --- paths ------------------------------------------------------------------------------------


def below_runs(path):
    """path relative to runs/, as a POSIX string, or ArchiveError when it is not below runs/."""
    path = pathlib.Path(path).resolve()
    try:
        rel = path.relative_to(RUNS.resolve())
    except ValueError:
        raise ArchiveError(f"{path} is not below {RUNS}: only runs below runs/ are archived") from None
    if rel == pathlib.Path("."):
        raise ArchiveError(f"{path} is runs/ itself: name a run folder or a file below it")
    return rel.as_posix()


def bundle_of(rel):
    """The archive file's name (without .jsonl) that holds rel ("study/PLAN/..." -> "study/PLAN",
    "NAME/..." -> "NAME"), or None for runs/study itself (every plan's)."""
    parts = rel.split("/")
    if parts[0] == "study":
        return "/".join(parts[:2]) if len(parts) > 1 else None
    return parts[0]


def archive_file(path):
    """The archive file that keeps the runs below path (which must be below runs/)."""
    bundle = bundle_of(below_runs(path))
    if bundle is None:
        raise ArchiveError(f"{path} holds every plan's runs: name a plan's folder (runs/study/PLAN) or one below it")
    return ARCHIVE / f"{bundle}.jsonl"


def is_below(rel, top):
    return rel == top or rel.startswith(top + "/")


def show(p):
    p = pathlib.Path(p)
    return p.relative_to(ROOT) if p.resolve().is_relative_to(ROOT.resolve()) else p


# --- the archive files ------------------------------------------------------------------------


def header(bundle):
    return {"format": FORMAT, "archive": bundle,
            "about": f"finished runs below runs/{bundle}/, one JSON object a line after this one "
                     "(research/README.md); restore: python -m hdca_research.runs_archive restore runs/" + bundle}


def read_archive(f):
    """(header, {path below runs/: entry}) of an archive file."""
    lines = pathlib.Path(f).read_bytes().decode("utf-8").splitlines()
    try:
        head = json.loads(lines[0]) if lines else {}
        if not isinstance(head, dict) or head.get("format") != FORMAT:
            raise ArchiveError(f"{show(f)}: not a format-{FORMAT} run archive (first line: format {head.get('format')!r})")
        entries = {}
        for ln in lines[1:]:
            if ln.strip():
                e = json.loads(ln)
                entries[e["path"]] = e
    except (ValueError, KeyError, AttributeError) as e:
        raise ArchiveError(f"{show(f)}: unreadable run archive ({e})") from None
    return head, entries


def write_archive(f, head, entries):
    """Header, then the entries in path order, one compact JSON object a line (written whole, then
    renamed over the old file)."""
    f = pathlib.Path(f)
    f.parent.mkdir(parents=True, exist_ok=True)
    lines = [json.dumps(head, ensure_ascii=False)]
    lines += [json.dumps(entries[p], ensure_ascii=False, separators=(",", ":")) for p in sorted(entries)]
    tmp = f.with_name(f.name + ".tmp")
    tmp.write_bytes(("\n".join(lines) + "\n").encode("utf-8"))
    os.replace(tmp, f)


# --- runs -------------------------------------------------------------------------------------


def is_finished(d):
    try:
        return json.loads((pathlib.Path(d) / "status.json").read_text()).get("state") == "finished"
    except (OSError, ValueError, AttributeError):
        return False


def read_text(p):
    """A file's exact text (no newline translation), or ArchiveError when it is not UTF-8."""
    try:
        return pathlib.Path(p).read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise ArchiveError(f"{p} is not UTF-8 text: not archived") from None


def thin_metrics(text):
    """metrics.jsonl as {"keys": METRIC_KEYS, "rows": one list of values per iteration}: null
    where the line lacks the key, trailing nulls left out. A line cut short by a crash is dropped,
    as the readers drop it."""
    rows = []
    for line in text.splitlines():
        try:
            m = json.loads(line)
        except ValueError:
            continue
        if not isinstance(m, dict):
            continue
        row = [m.get(k) for k in METRIC_KEYS]
        while row and row[-1] is None:
            row.pop()
        rows.append(row)
    return {"keys": list(METRIC_KEYS), "rows": rows}


def metrics_text(metrics):
    """The metrics.jsonl a thinned curve restores to: one compact JSON object per row, with the
    keys in order and the nulls left out."""
    out = []
    for row in metrics["rows"]:
        out.append(json.dumps({k: v for k, v in zip(metrics["keys"], row) if v is not None}, separators=(",", ":")))
    return "".join(x + "\n" for x in out)


def run_entry(d, rel):
    """The archive entry of finished run folder d (saved and commit are added by the caller)."""
    d = pathlib.Path(d)
    if not is_finished(d):
        raise ArchiveError(f"{d} is not a finished run (its status.json does not say finished): not archived")
    files = {name: read_text(d / name) for name in RUN_FILES if (d / name).is_file()}
    metrics = thin_metrics(read_text(d / "metrics.jsonl")) if (d / "metrics.jsonl").is_file() else None
    return {"path": rel, "kind": "run", "files": files, "metrics": metrics}


def newest_checkpoint(d):
    """The newest checkpoint file of run folder d (hdca-farm names them iter-NNNNNN.json), or None."""
    found = sorted((pathlib.Path(d) / "checkpoints").glob("iter-*.json"))
    return found[-1] if found else None


def parked_entry(d, rel):
    """The archive entry of unfinished run folder d: its files, its whole metrics.jsonl and its
    newest checkpoint, what `hdca-farm resume` needs to go on."""
    d = pathlib.Path(d)
    if is_finished(d):
        raise ArchiveError(f"{d} is finished: save it (runs_archive save), parking is for unfinished runs")
    if (d / "live.json").is_file() and (d / "lock").is_file() and is_locked(d / "lock"):
        raise ArchiveError(f"{d} is running: stop it first (its supervisor writes a checkpoint as it stops)")
    ckpt = newest_checkpoint(d)
    if ckpt is None:
        raise ArchiveError(f"{d} has no checkpoint to resume from: not parked")
    files = {name: read_text(d / name) for name in RUN_FILES if (d / name).is_file()}
    metrics = read_text(d / "metrics.jsonl") if (d / "metrics.jsonl").is_file() else ""
    return {"path": rel, "kind": "parked", "files": files, "metrics_text": metrics,
            "checkpoint": {"name": ckpt.name, "text": read_text(ckpt)}}


def is_locked(lock):
    """Whether a live supervisor holds the run's lock (flock), without taking it for long."""
    try:
        with open(lock, "rb") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            fcntl.flock(f, fcntl.LOCK_UN)
            return False
    except OSError:
        return False


def file_entry(p, rel):
    return {"path": rel, "kind": "file", "text": read_text(p)}


def content(entry):
    """An entry without when and from where it was saved (for "is this the same run?")."""
    return {k: v for k, v in entry.items() if k not in ("saved", "commit")}


def git_commit():
    try:
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return None


def stamped(entry, saved=None, commit=None):
    """The entry with when it was saved and from which commit, in the order a reader wants them."""
    if entry["kind"] not in ("run", "parked"):
        return entry
    saved = saved or datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    rest = {k: v for k, v in entry.items() if k not in ("path", "kind")}
    return {"path": entry["path"], "kind": entry["kind"], "saved": saved, "commit": commit, **rest}


def wanted(old, new, missing):
    """Whether new replaces old (None: not archived yet) in the archive."""
    if old is None:
        return True
    if old["kind"] == "parked" or new["kind"] == "parked":
        return content(old) != content(new)  # the run went on: the newer state replaces it
    if content(old) == content(new):
        return False  # the same run: keep when it was first saved
    if missing:
        return new["kind"] == "run" and not set(new["files"]) <= set(old.get("files", {}))
    return True


@contextlib.contextmanager
def locked():
    """Hold the archive's lock (an flock on research/archive/.lock): the tasks of a Slurm job
    array save and restore runs at the same time, and each save rewrites a whole archive file."""
    ARCHIVE.mkdir(parents=True, exist_ok=True)
    with open(ARCHIVE / ".lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def save_paths(paths, missing=False, park=False):
    """Archive run folders (thinned; with `park`, unfinished ones as they are, to resume) and
    files (as they are); returns [(path, archive file, whether it changed)]. An entry equal to the
    archived one is left as it is (so is its date)."""
    with locked():
        return _save_paths(paths, missing, park)


def _save_paths(paths, missing, park):
    todo = {}
    for p in paths:
        p = pathlib.Path(p)
        rel = below_runs(p)
        f = archive_file(p)
        if park:
            if not p.is_dir():
                raise ArchiveError(f"{p} is not a run folder: nothing to park")
            entry = parked_entry(p, rel)
        elif p.is_dir():
            entry = run_entry(p, rel)
        elif p.is_file():
            entry = file_entry(p, rel)
        else:
            raise ArchiveError(f"{p} does not exist: nothing to archive")
        todo.setdefault(f, []).append((p, entry))
    out = []
    commit = None
    for f, items in todo.items():
        head, entries = read_archive(f) if f.exists() else (header(bundle_of(items[0][1]["path"])), {})
        changed = False
        for p, entry in items:
            if wanted(entries.get(entry["path"]), entry, missing):
                commit = commit or git_commit()
                entries[entry["path"]] = stamped(entry, commit=commit)
                changed = True
                out.append((p, f, True))
            else:
                out.append((p, f, False))
        if changed:
            write_archive(f, head, entries)
    return out


def save(path, missing=False):
    """Archive one run folder or file; returns (archive file, whether it changed)."""
    _, f, changed = save_paths([path], missing)[0]
    return f, changed


def is_archived(path):
    """Whether the archive has an entry for path (a run folder or a file below runs/)."""
    f = archive_file(path)
    return f.exists() and below_runs(path) in read_archive(f)[1]


def write_run(entry, target, source):
    """Recreate a run folder from its entry (written next to target, then renamed into place)."""
    tmp = target.parent / f".{target.name}.restoring"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name, text in entry["files"].items():
        (tmp / name).write_bytes(text.encode("utf-8"))
    if entry["kind"] == "parked":
        # As it was left: hdca-farm resumes it from its checkpoint (no archive.json: it is not a
        # finished run to report, but one to go on with).
        (tmp / "metrics.jsonl").write_bytes(entry["metrics_text"].encode("utf-8"))
        (tmp / "checkpoints").mkdir()
        ckpt = entry["checkpoint"]
        (tmp / "checkpoints" / ckpt["name"]).write_bytes(ckpt["text"].encode("utf-8"))
        tmp.rename(target)
        return
    metrics = entry.get("metrics")
    if metrics is not None:
        (tmp / "metrics.jsonl").write_text(metrics_text(metrics))
    meta = {
        "format": FORMAT,
        "archive": str(show(source)),
        "saved": entry.get("saved"),
        "commit": entry.get("commit"),
        "source": f"runs/{entry['path']}",
        "metrics_keys": metrics["keys"] if metrics is not None else [],
        "dropped": DROPPED,
    }
    (tmp / "archive.json").write_text(json.dumps(meta, indent=2) + "\n")
    tmp.rename(target)


def archive_files_for(rel):
    """The archive files that may hold runs below rel."""
    bundle = bundle_of(rel)
    if bundle is not None:
        f = ARCHIVE / f"{bundle}.jsonl"
        return [f] if f.is_file() else []
    return sorted((ARCHIVE / rel).glob("*.jsonl"))


def restore(path, log=sys.stderr):
    """Recreate every archived run folder and file below path (a folder below runs/) that runs/
    lacks. A run folder is restored whole or not at all: one that exists here (finished or not) is
    left alone, so local work is never overwritten. Returns the number of run folders restored."""
    with locked():
        return _restore(path, log)


def _restore(path, log):
    top = below_runs(path)
    restored = 0
    for f in archive_files_for(top):
        _, entries = read_archive(f)
        chosen = [entries[p] for p in sorted(entries) if is_below(p, top)]
        for e in chosen:
            target = RUNS / e["path"]
            if e["kind"] in ("run", "parked"):
                if target.exists():
                    if e["kind"] == "run" and not is_finished(target):
                        print(f"runs_archive: {target} exists here unfinished; the archive has it finished "
                              f"({show(f)}): move it away to use the archived run", file=log)
                    continue
                target.parent.mkdir(parents=True, exist_ok=True)
                write_run(e, target, f)
                restored += 1
            elif not target.exists():  # a file outside the run folders (an overlay, a command)
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes(e["text"].encode("utf-8"))
    return restored


# --- format 1 (docs/runs: one folder per run) -------------------------------------------------


def pack(old_dir):
    """Convert a format-1 archive (a tree mirroring runs/: run folders with archive.json, other
    files as they were) into the archive files, merged into those that exist. Returns
    {archive file: entries added}."""
    old = pathlib.Path(old_dir)
    if not old.is_dir():
        raise ArchiveError(f"{old} is not a folder")
    run_dirs = sorted({m.parent for m in old.rglob("archive.json") if not m.parent.name.endswith(".tmp")})
    todo = {}
    for d in run_dirs:
        rel = d.relative_to(old).as_posix()
        try:
            meta = json.loads((d / "archive.json").read_text())
        except ValueError as e:
            raise ArchiveError(f"{d}/archive.json: {e}") from None
        if meta.get("format") != 1:
            raise ArchiveError(f"{d}/archive.json: format {meta.get('format')!r}, expected 1")
        entry = stamped(run_entry(d, rel), saved=meta.get("saved"), commit=meta.get("commit"))
        todo.setdefault(bundle_of(rel), []).append(entry)
    for p in sorted(old.rglob("*")):
        rel = p.relative_to(old).as_posix()
        if not p.is_file() or rel == "README.md" or any(d in run_dirs or d.name.endswith(".tmp") for d in p.parents):
            continue
        todo.setdefault(bundle_of(rel), []).append(file_entry(p, rel))
    out = {}
    for bundle, items in sorted(todo.items()):
        if bundle is None:
            raise ArchiveError(f"{old}: files directly below study/ belong to no plan: {[e['path'] for e in items]}")
        f = ARCHIVE / f"{bundle}.jsonl"
        head, entries = read_archive(f) if f.exists() else (header(bundle), {})
        for e in items:
            entries[e["path"]] = e
        write_archive(f, head, entries)
        out[f] = len(items)
    return out


# --- command line -----------------------------------------------------------------------------


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m hdca_research.runs_archive",
                                 description="The run archive (research/archive): save, restore, pack.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("save", help="archive finished run folders and files below runs/")
    s.add_argument("--missing", action="store_true",
                   help="only what the archive lacks (a run: or one of its files, e.g. a new eval-100.json)")
    s.add_argument("paths", nargs="+", metavar="PATH")
    k = sub.add_parser("park", help="archive unfinished run folders with their newest checkpoint, to resume later")
    k.add_argument("paths", nargs="+", metavar="RUN")
    r = sub.add_parser("restore", help="recreate the archived runs below a folder of runs/ that runs/ lacks")
    r.add_argument("paths", nargs="+", metavar="PATH")
    p = sub.add_parser("pack", help="convert a format-1 archive (one folder per run, e.g. docs/runs)")
    p.add_argument("old_dir", metavar="OLD_DIR")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "park":
            # A study run's variant overlay goes with it (resume reads the run's own config.toml,
            # but the study reports the variant from its overlay).
            overlays = [o for o in {pathlib.Path(p).parent / "overlay.toml" for p in args.paths} if o.is_file()]
            for path, f, changed in save_paths(args.paths, park=True) + save_paths(overlays, missing=True):
                if changed:
                    print(f"runs_archive: parked {path} in {show(f)}", file=sys.stderr)
        elif args.cmd == "save":
            for path, f, changed in save_paths(args.paths, args.missing):
                if changed:
                    print(f"runs_archive: saved {path} in {show(f)}", file=sys.stderr)
        elif args.cmd == "restore":
            for path in args.paths:
                n = restore(path)
                if n:
                    names = ", ".join(str(show(f)) for f in archive_files_for(below_runs(path)))
                    print(f"runs_archive: restored {n} run(s) below {path} from {names}", file=sys.stderr)
        else:
            for f, n in pack(args.old_dir).items():
                print(f"runs_archive: packed {n} entries into {show(f)}", file=sys.stderr)
    except ArchiveError as e:
        print(f"runs_archive: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
