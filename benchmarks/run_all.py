"""Run every ``benchmarks/bench_*.py`` and collect their results in one summary.

    .venv/bin/python benchmarks/run_all.py --out benchmarks/results [--only data,tokens,...] [--quick]
        [--timeout S] [--list]

Each bench runs as its own subprocess (``<python> benchmarks/bench_<name>.py --out DIR``) from the
repository root, one after another, with ``OMP_NUM_THREADS=1`` unless the caller set it.
``--quick`` is passed on only to the benches whose ``--help`` mentions ``--quick``. The runner
records each bench's exit code and wall time, keeps its stdout + stderr in
``DIR/logs/bench_<name>.log`` and writes ``DIR/summary.json`` and ``DIR/summary.md``: a status
table followed by the short ``bench_<name>*.md`` files the benches wrote during this run.

Runs accumulate: a bench left out by ``--only`` keeps its entry from an earlier run (with that
run's time stamp), so ``--only`` can re-run one bench without losing the others' summary lines.
Exit status: 0 when every bench that ran exited 0, 1 otherwise, 2 for a bad ``--only`` name.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BENCH_DIR = REPO / "benchmarks"
sys.path.insert(0, str(REPO))

from grbo.fsutil import atomic_write_json, atomic_write_text  # noqa: E402

HELP_TIMEOUT_S = 60.0
TAIL_LINES = 5


def discover(bench_dir: Path | None = None) -> dict[str, Path]:
    """Bench name (``bench_<name>.py`` -> ``<name>``) -> script path, sorted by name."""
    bench_dir = BENCH_DIR if bench_dir is None else bench_dir
    return {p.stem[len("bench_") :]: p for p in sorted(bench_dir.glob("bench_*.py"))}


def select(available: dict[str, Path], only: str | None) -> list[str]:
    """Names to run: all, or the comma-separated ``only`` list in the order given.

    Raises ``ValueError`` naming the unknown entries and the available ones."""
    if not only:
        return list(available)
    names = [n.strip().removeprefix("bench_").removesuffix(".py") for n in only.split(",") if n.strip()]
    unknown = [n for n in names if n not in available]
    if unknown or not names:
        raise ValueError(
            f"--only {only!r}: unknown bench(es) {unknown or '(none given)'}; "
            f"available: {', '.join(available)}"
        )
    return list(dict.fromkeys(names))


def supports_quick(script: Path, env: dict[str, str]) -> bool:
    """Whether ``script --help`` mentions ``--quick`` (False when --help fails or hangs)."""
    try:
        res = subprocess.run(
            [sys.executable, str(script), "--help"],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=HELP_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired:
        return False
    return res.returncode == 0 and "--quick" in res.stdout


def result_files(out: Path, name: str, names: list[str], since: float | None) -> list[Path]:
    """``bench_<name>.md`` / ``bench_<name>_*.md`` in ``out`` (not those of a longer bench name
    such as ``<name>_x``), modified at or after ``since`` (any age when ``since`` is None)."""
    longer = [n for n in names if n != name and n.startswith(name + "_")]
    found = []
    for p in sorted(out.glob(f"bench_{name}*.md")):
        stem = p.stem[len("bench_") :]
        if stem != name and not stem.startswith(name + "_"):
            continue
        if any(stem == n or stem.startswith(n + "_") for n in longer):
            continue
        if since is None or p.stat().st_mtime >= since:
            found.append(p)
    return found


def run_one(
    name: str, script: Path, out: Path, quick: bool, timeout: float | None, env: dict[str, str]
) -> dict:
    """Run one bench, its output to ``out/logs/bench_<name>.log``; returns its summary entry."""
    cmd = [sys.executable, str(script), "--out", str(out)] + (["--quick"] if quick else [])
    shown = " ".join([_short(Path(sys.executable)), _short(script), *cmd[2:]])
    log_path = out / "logs" / f"bench_{name}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    started = time.time()
    t0 = time.perf_counter()
    status = "ok"
    with open(log_path, "w", encoding="utf-8") as log:
        log.write("$ " + shown + "\n")
        log.flush()
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            rc = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait()
            status = "timeout"
        except KeyboardInterrupt:
            proc.kill()
            proc.wait()
            raise
    wall = time.perf_counter() - t0
    if status == "ok" and rc != 0:
        status = "failed"
    return {
        "name": name,
        "command": shown,
        "status": status,
        "returncode": rc,
        "wall_s": round(wall, 2),
        "started_utc": dt.datetime.fromtimestamp(started, dt.timezone.utc).isoformat(timespec="seconds"),
        "started_epoch": started,
        "quick": quick,
        "log": str(log_path.relative_to(out)),
        "tail": _tail(log_path),
    }


def _short(path: Path) -> str:
    """``path`` relative to the repository root when it lies inside it (for readable commands)."""
    try:
        return str(path.absolute().relative_to(REPO))
    except ValueError:
        return str(path)


def _tail(path: Path, lines: int = TAIL_LINES) -> list[str]:
    text = path.read_text(encoding="utf-8", errors="replace").splitlines()
    return text[-lines:]


def _demote(markdown: str) -> str:
    """Push every heading of a bench's md down three levels so it nests under its file name."""
    out, fenced = [], False
    for line in markdown.splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
        out.append("###" + line if line.startswith("#") and not fenced else line)
    return "\n".join(out)


def render_summary(entries: dict[str, dict], out: Path, names: list[str]) -> str:
    """summary.md text: a status table, then each bench's fresh result files inline."""
    lines = [
        "# Benchmark summary",
        "",
        f"Written {dt.datetime.now(dt.timezone.utc).isoformat(timespec='seconds')} by "
        f"`benchmarks/run_all.py` on {platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}. Logs in `logs/`.",
        "",
        "| bench | status | exit code | wall s | run at (UTC) | quick | result files |",
        "|---|---|--:|--:|---|---|---|",
    ]
    sections = []
    for name in sorted(entries):
        e = entries[name]
        files = result_files(out, name, names, e["started_epoch"] - 1.0)
        shown = ", ".join(f"`{p.name}`" for p in files) or "none written"
        lines.append(
            f"| {name} | {e['status']} | {e['returncode']} | {e['wall_s']:.1f} | "
            f"{e['started_utc']} | {'yes' if e['quick'] else 'no'} | {shown} |"
        )
        body = [f"## {name}", "", f"`{e['command']}`: {e['status']} in {e['wall_s']:.1f} s", ""]
        if e["status"] != "ok":
            body += ["Last lines of the log:", "", "```", *e["tail"], "```", ""]
        for p in files:
            body += [f"### {p.name}", "", _demote(p.read_text(encoding="utf-8").strip()), ""]
        sections.append("\n".join(body))
    return "\n".join(lines) + "\n\n" + "\n".join(sections)


def load_entries(path: Path) -> dict[str, dict]:
    """Entries of an earlier ``summary.json`` (empty if absent or unreadable)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return {e["name"]: e for e in data["benches"]}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def write_summary(entries: dict[str, dict], out: Path, names: list[str]) -> None:
    atomic_write_json(out / "summary.json", {"benches": [entries[n] for n in sorted(entries)]})
    atomic_write_text(out / "summary.md", render_summary(entries, out, names))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=BENCH_DIR / "results")
    ap.add_argument("--only", help="comma-separated bench names, e.g. data,tokens (default: all)")
    ap.add_argument("--quick", action="store_true", help="pass --quick to the benches that accept it")
    ap.add_argument("--timeout", type=float, default=None, help="seconds per bench (default: none)")
    ap.add_argument("--list", action="store_true", help="list the benches and exit")
    args = ap.parse_args(argv)

    available = discover()
    if args.list:
        print("\n".join(f"{n}\t{p.relative_to(REPO)}" for n, p in available.items()))
        return 0
    try:
        names = select(available, args.only)
    except ValueError as exc:
        print(f"run_all: {exc}", file=sys.stderr)
        return 2
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))

    entries = {n: e for n, e in load_entries(out / "summary.json").items() if n in available}
    failed = 0
    try:
        for name in names:
            quick = args.quick and supports_quick(available[name], env)
            print(f"[run_all] {name}: running{' (--quick)' if quick else ''} ...", flush=True)
            entry = run_one(name, available[name], out, quick, args.timeout, env)
            entries[name] = entry
            failed += entry["status"] != "ok"
            print(
                f"[run_all] {name}: {entry['status']} (exit {entry['returncode']}) "
                f"in {entry['wall_s']:.1f} s; log {out / entry['log']}",
                flush=True,
            )
            write_summary(entries, out, list(available))
    except KeyboardInterrupt:
        write_summary(entries, out, list(available))
        print("[run_all] interrupted; summary holds the benches finished so far", file=sys.stderr)
        return 130
    write_summary(entries, out, list(available))
    print(f"[run_all] {len(names) - failed}/{len(names)} ok; summary {out / 'summary.md'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
