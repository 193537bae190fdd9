"""A seeded mutation fuzzer of episode bags and session indexes (test helper, issue #10).

Each case copies one episode bag of ``data/sample`` (or its session index) into a fresh
folder, damages it one way - the mutation kinds below: the damage a broken disk, a
killed recorder, a hand-edited ``metadata.yaml`` or a hostile user makes - and reads it
back with :func:`dexvitac_lib.io.bag.read_episode` (or :func:`session.load_session`). The
result is classified against the undamaged read:

* ``identical``: the same data (every stream, stamp, field and the intrinsics);
* ``flagged``: different data, and the read report says so (recovered, truncated, index
  mismatch or another read warning; for an index: the bad entry refused with a reason);
* ``clear error``: a project error (RecordingError / ConfigError) naming the file;
* ``raw exception``: any other exception (a bug);
* ``hang``: no answer within the case's time limit (a bug);
* ``silent difference``: different data and nothing said (a bug).

The mutation offsets come from the MCAP file's own record layout, parsed here
independently of ``bag.py`` (so the fuzzer does not share the reader's mistakes).
"""
from __future__ import annotations

import json
import os
import random
import shutil
import signal
import struct
import time
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import yaml

from dexvitac_lib.errors import DexViTacError

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"
OUTCOMES = ("identical", "flagged", "clear error", "raw exception", "hang", "silent difference")
BUGS = ("raw exception", "hang", "silent difference")
CASE_TIMEOUT_S = 30
_MAGIC = b"\x89MCAP0\r\n"


# ----------------------------------------------------------------------------- MCAP layout
@dataclass
class Layout:
    """Top-level records of an MCAP file: (opcode, offset, total length) in file order."""

    records: list[tuple[int, int, int]]
    summary_start: int

    def of(self, op: int) -> list[tuple[int, int]]:
        return [(off, n) for o, off, n in self.records if o == op]


def layout(data: bytes) -> Layout:
    pos, recs = 8, []
    while pos + 9 <= len(data):
        op = data[pos]
        (n,) = struct.unpack_from("<Q", data, pos + 1)
        recs.append((op, pos, 9 + n))
        pos += 9 + n
        if op == 0x02:
            break
    footer = [off for op, off, _ in recs if op == 0x02]
    start = struct.unpack_from("<Q", data, footer[0] + 9)[0] if footer else 0
    return Layout(recs, start)


def _chunk_data_span(data: bytes, off: int) -> tuple[int, int, int]:
    """(crc offset, compressed data start, compressed data end) of the chunk record at off."""
    body = off + 9
    (slen,) = struct.unpack_from("<I", data, body + 28)
    p = body + 32 + slen
    (clen,) = struct.unpack_from("<Q", data, p)
    return body + 24, p + 8, p + 8 + clen


# ----------------------------------------------------------------------------- mutations
Mutation = Callable[[random.Random, Path, dict[str, Any]], str]
MUTATIONS: dict[str, Mutation] = {}


def mutation(name: str) -> Callable[[Mutation], Mutation]:
    def add(fn: Mutation) -> Mutation:
        MUTATIONS[name] = fn
        return fn
    return add


def _mcap(bag: Path) -> Path:
    return next(bag.glob("*.mcap"))


def _edit(bag: Path, fn: Callable[[bytearray], str]) -> str:
    f = _mcap(bag)
    data = bytearray(f.read_bytes())
    what = fn(data)
    f.write_bytes(bytes(data))
    return what


@mutation("truncate")
def _truncate(rng, bag, ctx):
    return _edit(bag, lambda d: _cut(d, rng))


def _cut(d: bytearray, rng) -> str:
    at = int(len(d) * rng.choice([rng.uniform(0.01, 0.999), 0.5, 0.95]))
    del d[at:]
    return f"cut at byte {at}"


@mutation("truncate_killed_recorder")
def _truncate_killed(rng, bag, ctx):
    (bag / "metadata.yaml").unlink()
    return _edit(bag, lambda d: _cut(d, rng)) + ", no metadata.yaml"


@mutation("bit_flip")
def _bit_flip(rng, bag, ctx):
    def fn(d):
        k = rng.randint(1, 8)
        offs = [rng.randrange(len(d)) for _ in range(k)]
        for o in offs:
            d[o] ^= 1 << rng.randrange(8)
        return f"{k} bits flipped at {offs}"
    return _edit(bag, fn)


@mutation("flip_in_chunk")
def _flip_in_chunk(rng, bag, ctx):
    def fn(d):
        off, _ = rng.choice(layout(bytes(d)).of(0x06))
        _, a, b = _chunk_data_span(bytes(d), off)
        o = rng.randrange(a, b)
        d[o] ^= 1 << rng.randrange(8)
        return f"bit flipped at byte {o} inside the chunk at {off}"
    return _edit(bag, fn)


@mutation("flip_in_chunk_without_crc")
def _flip_no_crc(rng, bag, ctx):
    def fn(d):
        off, _ = rng.choice(layout(bytes(d)).of(0x06))
        crc, a, b = _chunk_data_span(bytes(d), off)
        d[crc : crc + 4] = b"\0\0\0\0"
        o = rng.randrange(a, b)
        d[o] ^= 1 << rng.randrange(8)
        return f"CRC of the chunk at {off} zeroed, bit flipped at byte {o}"
    return _edit(bag, fn)


@mutation("insert_bytes")
def _insert(rng, bag, ctx):
    def fn(d):
        n, o = rng.randint(1, 64), rng.randrange(8, len(d))
        d[o:o] = bytes(rng.randrange(256) for _ in range(n))
        return f"{n} bytes inserted at {o}"
    return _edit(bag, fn)


@mutation("delete_bytes")
def _delete(rng, bag, ctx):
    def fn(d):
        n, o = rng.randint(1, 64), rng.randrange(8, len(d) - 64)
        del d[o : o + n]
        return f"{n} bytes deleted at {o}"
    return _edit(bag, fn)


@mutation("duplicate_chunk")
def _dup_chunk(rng, bag, ctx):
    def fn(d):
        chunks = layout(bytes(d)).of(0x06)
        off, n = rng.choice(chunks)
        to = rng.choice([off + n, chunks[-1][0] + chunks[-1][1]])
        d[to:to] = d[off : off + n]
        return f"chunk at {off} copied to {to}"
    return _edit(bag, fn)


@mutation("swap_chunks")
def _swap(rng, bag, ctx):
    def fn(d):
        chunks = layout(bytes(d)).of(0x06)
        i = rng.randrange(len(chunks) - 1)
        (a, na), (b, nb) = chunks[i], chunks[i + 1]
        first, second = bytes(d[a : a + na]), bytes(d[b : b + nb])
        d[a : b + nb] = second + d[a + na : b] + first
        return f"chunks {i} and {i + 1} swapped"
    return _edit(bag, fn)


@mutation("chunk_index_time")
def _cidx_time(rng, bag, ctx):
    def fn(d):
        off, _ = rng.choice(layout(bytes(d)).of(0x08))
        o = off + 9 + rng.choice([0, 8]) + rng.randrange(8)
        d[o] ^= 1 << rng.randrange(8)
        return f"chunk index at {off}: time bit flipped at {o}"
    return _edit(bag, fn)


@mutation("chunk_header_time")
def _chunk_time(rng, bag, ctx):
    def fn(d):
        off, _ = rng.choice(layout(bytes(d)).of(0x06))
        o = off + 9 + rng.choice([0, 8]) + rng.randrange(8)
        d[o] ^= 1 << rng.randrange(8)
        return f"chunk at {off}: header time bit flipped at {o}"
    return _edit(bag, fn)


@mutation("statistics_count")
def _stats(rng, bag, ctx):
    def fn(d):
        (off, n), = layout(bytes(d)).of(0x0B)
        o = rng.randrange(off + 9 + 46, off + n)  # inside the per-channel counts
        d[o] ^= 1 << rng.randrange(8)
        return f"statistics: bit flipped at {o}"
    return _edit(bag, fn)


def _meta(bag: Path, fn: Callable[[dict], str]) -> str:
    f = bag / "metadata.yaml"
    doc = yaml.safe_load(f.read_text())
    what = fn(doc["rosbag2_bagfile_information"])
    f.write_text(yaml.safe_dump(doc))
    return what


def _topic(rng, info) -> dict:
    return rng.choice(info["topics_with_message_count"])


@mutation("metadata_rename_topic")
def _meta_rename(rng, bag, ctx):
    def fn(info):
        t = _topic(rng, info)["topic_metadata"]
        t["name"] = t["name"] + rng.choice(["_x", "/renamed"])
        return f"topic renamed to {t['name']}"
    return _meta(bag, fn)


@mutation("metadata_retype_topic")
def _meta_retype(rng, bag, ctx):
    def fn(info):
        t = _topic(rng, info)["topic_metadata"]
        t["type"] = rng.choice(["std_msgs/msg/String", "sensor_msgs/msg/Imu"])
        return f"{t['name']} retyped {t['type']}"
    return _meta(bag, fn)


@mutation("metadata_drop_topic")
def _meta_drop(rng, bag, ctx):
    def fn(info):
        rows = info["topics_with_message_count"]
        gone = rows.pop(rng.randrange(len(rows)))
        return f"{gone['topic_metadata']['name']} removed from metadata.yaml"
    return _meta(bag, fn)


@mutation("metadata_file_twice")
def _meta_twice(rng, bag, ctx):
    def fn(info):
        info["relative_file_paths"] = info["relative_file_paths"] * 2
        info["files"] = info["files"] * 2
        return "file listed twice"
    return _meta(bag, fn)


@mutation("metadata_count")
def _meta_count(rng, bag, ctx):
    def fn(info):
        t = _topic(rng, info)
        t["message_count"] = max(0, t["message_count"] + rng.choice([-1, 1, 100, -t["message_count"]]))
        return f"{t['topic_metadata']['name']} count set to {t['message_count']}"
    return _meta(bag, fn)


@mutation("metadata_garbage")
def _meta_garbage(rng, bag, ctx):
    f = bag / "metadata.yaml"
    text = bytearray(f.read_bytes())
    choice = rng.randrange(3)
    if choice == 0:
        f.write_bytes(bytes(rng.randrange(256) for _ in range(rng.randint(1, 400))))
        return "metadata.yaml replaced by random bytes"
    if choice == 1:
        f.write_bytes(bytes(text[: rng.randrange(len(text))]))
        return "metadata.yaml cut"
    f.write_text("rosbag2_bagfile_information: [1, 2]\n")
    return "metadata.yaml of the wrong shape"


@mutation("metadata_missing")
def _meta_missing(rng, bag, ctx):
    (bag / "metadata.yaml").unlink()
    return "metadata.yaml deleted"


@mutation("foreign_mcap")
def _foreign(rng, bag, ctx):
    other = rng.choice([e for e in ctx["episodes"] if e != bag.name])
    shutil.copyfile(SAMPLE / other / f"{other}.mcap", bag / f"{other}.mcap")
    return f"{other}.mcap merged in"


@mutation("duplicate_file")
def _dup_file(rng, bag, ctx):
    f = _mcap(bag)
    shutil.copyfile(f, bag / f"{f.stem}_copy.mcap")
    return "storage file duplicated"


@mutation("file_system")
def _fs(rng, bag, ctx):
    f = _mcap(bag)
    kind = rng.choice(["directory", "dangling_symlink", "symlink", "fifo", "device", "zero_length",
                       "sparse_huge", "sparse_tail", "no_read_permission", "metadata_fifo", "metadata_directory"])
    if kind in ("metadata_fifo", "metadata_directory"):
        (bag / "metadata.yaml").unlink()
        os.mkfifo(bag / "metadata.yaml") if kind == "metadata_fifo" else (bag / "metadata.yaml").mkdir()
        return kind
    if kind == "symlink":
        real = bag / ".real"
        f.rename(real)
        f.symlink_to(real.name)
        return kind
    if kind == "sparse_tail":
        with f.open("r+b") as fh:
            fh.truncate(f.stat().st_size + (4 << 30))
        return kind
    if kind == "no_read_permission":
        f.chmod(0)
        return kind
    make_odd_file(f, kind)
    return kind


ODD_FILES = ("directory", "dangling_symlink", "fifo", "device", "zero_length", "sparse_huge")


def make_odd_file(f: Path, kind: str) -> None:
    """Put an oddity of ``kind`` (one of :data:`ODD_FILES`) in the place of the file ``f``:
    a directory, a dangling symlink, a FIFO, a link to /dev/zero, an empty file or an 8 GiB
    sparse file."""
    f.unlink()
    if kind == "directory":
        f.mkdir()
    elif kind == "dangling_symlink":
        f.symlink_to("nowhere.mcap")
    elif kind == "fifo":
        os.mkfifo(f)
    elif kind == "device":
        f.symlink_to("/dev/zero")
    elif kind == "zero_length":
        f.write_bytes(b"")
    elif kind == "sparse_huge":
        with f.open("wb") as fh:
            fh.truncate(8 << 30)
    else:
        raise ValueError(f"unknown file oddity {kind!r} (choose from {ODD_FILES})")


# ----------------------------------------------------------------------------- classification
class Hang(BaseException):
    """A time limit ran out; a BaseException, so no ``except Exception`` in the reader swallows it."""


@contextmanager
def time_limit(seconds: int) -> Iterator[None]:
    """Raise :class:`Hang` inside the block once ``seconds`` have passed (SIGALRM: main thread)."""
    def alarm(signum, frame):
        raise Hang()

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def same_episode(a, b) -> bool:
    """Equal streams (names, stamps, device stamps, every field) and intrinsics."""
    if set(a.streams) != set(b.streams) or a.intrinsics != b.intrinsics:
        return False
    for k, x in a.streams.items():
        y = b.streams[k]
        if not np.array_equal(x.host_ns, y.host_ns):
            return False
        if (x.device_ns is None) != (y.device_ns is None):
            return False
        if x.device_ns is not None and not np.array_equal(x.device_ns, y.device_ns):
            return False
        if set(x.fields) != set(y.fields):
            return False
        for f, v in x.fields.items():
            w = y.fields[f]
            if v.dtype == object:
                if len(v) != len(w) or any(bytes(p) != bytes(q) for p, q in zip(v, w)):
                    return False
            elif not np.array_equal(v, w, equal_nan=True):
                return False
    return True


def read_flags(md: dict[str, Any]) -> list[str]:
    return (list(md.get("recovery", [])) if md.get("recovered") else []) + list(md.get("warnings", []))


@dataclass
class Result:
    episode: str
    kind: str
    seed: int
    what: str
    outcome: str
    detail: str = ""
    gate_excludes: bool | None = None  # flagged cases: does the quality gate keep it out of training?


@dataclass
class Report:
    results: list[Result] = field(default_factory=list)
    wall_s: float = 0.0

    def counts(self) -> Counter:
        return Counter(r.outcome for r in self.results)

    def bugs(self) -> list[Result]:
        return [r for r in self.results if r.outcome in BUGS]

    def table(self) -> str:
        c = self.counts()
        kinds = sorted({r.kind for r in self.results})
        width = max(len(k) for k in kinds + ["mutation"])
        head = f"{'mutation':<{width}} " + " ".join(f"{o:>9.9}" for o in OUTCOMES)
        lines = [head, "-" * len(head)]
        for k in kinds:
            ck = Counter(r.outcome for r in self.results if r.kind == k)
            lines.append(f"{k:<{width}} " + " ".join(f"{ck.get(o, 0):>9}" for o in OUTCOMES))
        lines.append("-" * len(head))
        lines.append(f"{'total':<{width}} " + " ".join(f"{c.get(o, 0):>9}" for o in OUTCOMES))
        flagged = [r for r in self.results if r.outcome == "flagged" and r.gate_excludes is not None]
        noted = sum(1 for r in self.results if r.outcome == "identical" and r.detail)
        lines.append(f"{len(self.results)} cases in {self.wall_s:.1f} s; of {len(flagged)} flagged episodes the "
                     f"quality gate excludes {sum(r.gate_excludes for r in flagged)} from training; "
                     f"{noted} identical reads still named the damage in their read report")
        return "\n".join(lines)


def _restore_permissions(folder: Path) -> None:
    for p in folder.rglob("*"):
        if not p.is_symlink() and p.is_file():
            p.chmod(0o644)


def run_bag_case(episode: str, kind: str, seed: int, work: Path, baseline, ctx: dict[str, Any]) -> Result:
    """One mutated copy of ``episode``, read and classified."""
    from dexvitac_lib.io import bag
    from dexvitac_lib.process import quality

    rng = random.Random(f"{episode}/{kind}/{seed}")
    case = work / f"{episode}-{kind}-{seed}" / episode
    case.parent.mkdir(parents=True)
    shutil.copytree(SAMPLE / episode, case, ignore=shutil.ignore_patterns("truth.parquet", "tactile_truth.npz"))
    what = MUTATIONS[kind](rng, case, ctx)
    try:
        with time_limit(CASE_TIMEOUT_S):
            ep = bag.read_episode(case)
    except Hang:
        return Result(episode, kind, seed, what, "hang")
    except DexViTacError as exc:
        named = str(case) in str(exc) or case.name in str(exc)
        return Result(episode, kind, seed, what, "clear error" if named else "raw exception", str(exc)[:300])
    except Exception as exc:  # noqa: BLE001 - this is what the fuzzer looks for
        return Result(episode, kind, seed, what, "raw exception", f"{type(exc).__name__}: {exc}"[:300])
    finally:
        _restore_permissions(case.parent)
        shutil.rmtree(case.parent, ignore_errors=True)
    flags = read_flags(ep.metadata)
    if same_episode(ep, baseline):
        return Result(episode, kind, seed, what, "identical", flags[0][:300] if flags else "")
    if not flags:
        return Result(episode, kind, seed, what, "silent difference")
    verdict = quality.check_episode(ep, quality.QualityConfig(required_streams=tuple(baseline.streams)))
    read_reasons = [r for r in verdict.reasons if r.split(":")[0] in ("recovered", "truncated", "index mismatch")]
    return Result(episode, kind, seed, what, "flagged", flags[0][:300], gate_excludes=bool(read_reasons))


# ----------------------------------------------------------------------------- session index
SESSION_MUTATIONS = ("escaping_id", "duplicate_id", "path_to_other_session", "absolute_path", "unsafe_task",
                     "unsafe_operator", "missing_key", "wrong_type", "nan_duration", "not_an_object",
                     "symlink_escape", "empty_id", "same_bag_twice")


def mutate_index(rng: random.Random, kind: str, doc: dict, root: Path) -> str:
    eps = doc["episodes"]
    e = rng.choice(eps)
    if kind == "escaping_id":
        e["episode_id"] = rng.choice(["../../escaped_x", "../x", "a/b", "..", ".hidden", "x\x00y"])
    elif kind == "duplicate_id":
        other = rng.choice([x for x in eps if x is not e])
        e["episode_id"] = other["episode_id"]
    elif kind == "path_to_other_session":
        other = root.parent / "other"
        (other / "fruit_0000").mkdir(parents=True, exist_ok=True)
        e["path"] = "../other/fruit_0000"
    elif kind == "absolute_path":
        e["path"] = str((root / e["path"]).resolve())
    elif kind == "unsafe_task":
        e["task"] = rng.choice(["../x", "a/b", "", "x\ny"])
    elif kind == "unsafe_operator":
        e["operator"] = rng.choice(["../op", "op/1", "\x01"])
    elif kind == "missing_key":
        del e[rng.choice(list(e))]
    elif kind == "wrong_type":
        k = rng.choice(["start_ns", "end_ns", "duration_s", "task", "episode_id"])
        e[k] = rng.choice([None, [1], {"a": 1}, "abc", True])
    elif kind == "nan_duration":
        e["duration_s"] = rng.choice([float("nan"), float("inf"), -1.0])
    elif kind == "not_an_object":
        eps[eps.index(e)] = rng.choice([7, "x", None, []])
    elif kind == "symlink_escape":
        (root / "link").symlink_to(root.parent)
        e["path"] = "link/" + e["path"]
    elif kind == "empty_id":
        e["episode_id"] = ""
    elif kind == "same_bag_twice":
        other = rng.choice([x for x in eps if x is not e])
        e["path"] = other["path"]
    return f"{kind} on entry {eps.index(e) if e in eps else '?'}"


def run_index_case(kind: str, seed: int, work: Path) -> Result:
    """A session index (of the sample's 20 episodes) damaged one way, loaded
    and classified: every entry not refused must still name its own bag under its own id."""
    from dexvitac_lib.io.session import load_session

    rng = random.Random(f"index/{kind}/{seed}")
    root = work / f"index-{kind}-{seed}" / "session"
    root.mkdir(parents=True)
    doc = json.loads((SAMPLE / "session.json").read_text())
    for e in doc["episodes"]:  # the index is checked before any bag is read: empty folders do
        (root / e["path"]).mkdir()
    truth = {e["episode_id"]: (root / e["path"]).resolve() for e in doc["episodes"]}
    what = mutate_index(rng, kind, doc, root)
    (root / "session.json").write_text(json.dumps(doc))
    try:
        s = load_session(root)
    except DexViTacError as exc:
        return Result("session", kind, seed, what, "clear error", str(exc)[:300])
    except Exception as exc:  # noqa: BLE001
        return Result("session", kind, seed, what, "raw exception", f"{type(exc).__name__}: {exc}"[:300])
    finally:
        shutil.rmtree(root.parent, ignore_errors=True)
    wrong = [r.episode_id for r in s.episodes if truth.get(r.episode_id) != (s.root / r.path).resolve()]
    if wrong:
        return Result("session", kind, seed, what, "silent difference", f"loaded with the wrong bag: {wrong}")
    if len(s.episodes) == len(doc["episodes"]):
        return Result("session", kind, seed, what, "identical")
    if s.rejected and all(s.rejected.values()):
        return Result("session", kind, seed, what, "flagged", next(iter(s.rejected.values()))[:300])
    return Result("session", kind, seed, what, "silent difference", "an entry vanished without a reason")


# ----------------------------------------------------------------------------- driver
def run_fuzz(work: Path, cases_per_kind: int, episodes: list[str] | None = None, index_cases_per_kind: int = 0,
             seed: int = 0, progress: bool = False) -> Report:
    """``cases_per_kind`` cases of every bag mutation spread over ``episodes`` (default:
    all of data/sample), plus ``index_cases_per_kind`` of every index mutation."""
    from tqdm.auto import tqdm

    import logging

    from dexvitac_lib.io import bag

    logging.getLogger(bag.__name__).setLevel(logging.ERROR)  # each recovery logs a line: thousands here
    doc = json.loads((SAMPLE / "session.json").read_text())
    all_eps = [e["episode_id"] for e in doc["episodes"]]
    episodes = episodes or all_eps
    ctx = {"episodes": all_eps}
    plan = [(episodes[(seed + i) % len(episodes)], kind, seed * 100_003 + i)
            for kind in MUTATIONS for i in range(cases_per_kind)]
    plan.sort(key=lambda p: p[0])  # one baseline in memory at a time
    report = Report()
    t0 = time.perf_counter()
    baseline_of: dict[str, Any] = {}
    for ep_id, kind, s in tqdm(plan, desc="fuzz bags", disable=not progress):
        if ep_id not in baseline_of:
            baseline_of = {ep_id: bag.read_episode(SAMPLE / ep_id)}
        report.results.append(run_bag_case(ep_id, kind, s, work, baseline_of[ep_id], ctx))
    for kind in SESSION_MUTATIONS:
        for i in range(index_cases_per_kind):
            report.results.append(run_index_case(kind, seed * 100_003 + i, work))
    report.wall_s = time.perf_counter() - t0
    return report
