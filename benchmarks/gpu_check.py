"""One-GPU device check, in under 8 minutes: the smoke training of the three stages on the GPU, training
throughput (fp32 vs bf16), inference latency at batch 1 and the data pipeline, written to one JSON and one
Markdown summary.

    python benchmarks/gpu_check.py [--out gpu-check-<date>] [--only smoke throughput latency data]
    benchmarks/gpu_check.sh [...]          # the same, with ${PYTHON:-.venv/bin/python}
    python benchmarks/gpu_check.py --cpu-dry-run --out /tmp/gpu-check   # every code path on the CPU, ~1 minute

Steps (each records its wall time and ``status`` ``ok`` or ``failed`` with the error; a failed step does not
stop the others, and the script exits 1 at the end if any failed):

1. ``smoke``: ``python -m reloc.train experiment=smoke trainer=gpu paths.output_root=<out>/smoke baseline=null``
   as a subprocess (log in ``<out>/smoke.log``); checks that every stage wrote its ``metrics.json`` under
   ``<out>/smoke/smoke/`` (the smoke experiment's ``name``) and that every number in stage three's is finite;
2. ``throughput``: dual-stream training samples/s at crop 224, batch 64, fp32 (the baseline) vs bf16 autocast
   (``train_throughput.run``);
3. ``latency``: inference latency at batch 1, crop 224, on the GPU and the CPU (``latency.measure``; the
   baseline: the eager PyTorch network);
4. ``data``: the data pipeline, per-sample PIL/NumPy baseline vs the decode-once cache with the encoding
   on the GPU (``data_pipeline.run``).

Writes ``<out>/gpu_check.json`` (machine, command, date, ``dry_run``, every step's status, wall time, result
or error) and ``<out>/gpu_check.md`` (one Markdown summary with the machine line, the command and the date),
both rewritten after every step, so a run that is cut short still leaves what it measured.

``--cpu-dry-run`` runs every step on the CPU in about a minute: the smoke job with ``trainer=gpu
trainer.accelerator=cpu`` (the GPU trainer config still composes; its ``16-mixed`` precision is replaced by
Lightning with ``bf16-mixed`` on a CPU, noted in the JSON), and the tiny backbone, crop 32 and batch 2 for
steps 2-4; the JSON says ``"dry_run": true``. Without a GPU and without ``--cpu-dry-run`` it exits with
code 2 and a one-line message. ``--data-root`` points the smoke job (``data.root=``) and the data-pipeline
step at a 7-Scenes-layout folder instead of rendering the benchmarks (which needs EGL).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from datetime import date
from pathlib import Path

import torch

if str(Path(__file__).resolve().parent) not in sys.path:  # the other scripts, also when loaded by file location
    sys.path.insert(0, str(Path(__file__).resolve().parent))
import data_pipeline  # noqa: E402
import latency  # noqa: E402
import train_throughput  # noqa: E402
from common import command_line, machine, section  # noqa: E402

from reloc.common.atomic import write_json, write_text  # noqa: E402

STEPS = ("smoke", "throughput", "latency", "data")
TITLES = {"smoke": "Smoke training (three stages)", "throughput": "Training throughput",
          "latency": "Inference latency", "data": "Data pipeline"}
NO_GPU = ("gpu_check: no CUDA GPU here (torch.cuda.is_available() is False); "
          "run with --cpu-dry-run to check the code paths on the CPU")


# ------------------------------------------------------------------------------------------------ steps


def numbers(obj, path: str = "") -> list[tuple[str, float]]:
    """Every number in a JSON value, with its path (``test.fused.all.median_position_m``); booleans are not."""
    if isinstance(obj, bool):
        return []
    if isinstance(obj, (int, float)):
        return [(path, float(obj))]
    if isinstance(obj, dict):
        return [n for k, v in obj.items() for n in numbers(v, f"{path}.{k}" if path else str(k))]
    if isinstance(obj, list):
        return [n for i, v in enumerate(obj) for n in numbers(v, f"{path}[{i}]")]
    return []


def check_metrics(path: Path) -> dict:
    """Stage three's ``metrics.json``: present, with numbers, every one finite; a summary of it."""
    if not path.is_file():
        raise FileNotFoundError(f"the smoke job wrote no {path}")
    m = json.loads(path.read_text(encoding="utf-8"))
    nums = numbers(m)
    if not nums:
        raise ValueError(f"{path} holds no numbers")
    bad = [p for p, v in nums if not math.isfinite(v)]
    if bad:
        raise ValueError(f"{path}: {len(bad)} non-finite number(s): {', '.join(bad[:5])}")
    fused = m.get("test", {}).get("fused", {}).get("all", {})
    return {"metrics": str(path), "numbers": len(nums), "steps": m.get("steps"), "train_time_s": m.get("train_time_s"),
            "val": m.get("val"), "test_fused_all": fused or None}


def smoke(args, out: Path) -> dict:
    root = out / "smoke"
    if root.exists():
        shutil.rmtree(root)  # a fresh run, not a resumed or mixed one
    cmd = [sys.executable, "-m", "reloc.train", "experiment=smoke", "trainer=gpu", f"paths.output_root={root}",
           "baseline=null", "trainer.enable_progress_bar=false"]
    if args.cpu_dry_run:
        cmd.append("trainer.accelerator=cpu")
    if args.data_root:
        cmd.append(f"data.root={args.data_root}")
    log = out / "smoke.log"
    with open(log, "w", encoding="utf-8") as f:
        try:
            rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, timeout=args.smoke_timeout).returncode
        except subprocess.TimeoutExpired:
            raise TimeoutError(f"the smoke job ran past {args.smoke_timeout}s (log: {log})") from None
    text = log.read_text(encoding="utf-8", errors="replace")
    if rc != 0:
        lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
        errors = [ln for ln in lines if re.match(r"^[\w.]*(Error|Exception)\b", ln)]
        raise RuntimeError(f"the smoke job exited {rc} (log: {log}): {(errors or lines or [''])[-1]}")
    exp = root / "smoke"
    missing = [s for s in ("separate", "finetune_fc", "finetune_all") if not (exp / s / "metrics.json").is_file()]
    if missing:
        found = sorted(str(p.relative_to(root)) for p in root.glob("*/*/metrics.json"))
        raise FileNotFoundError(f"no metrics.json of stage(s) {missing} under {exp} (found: {found})")
    res = {"command": " ".join(["python", *cmd[1:]]), "log": str(log),
           **check_metrics(exp / "finetune_all" / "metrics.json")}
    amp = sorted(set(re.findall(r"Using (\S+) Automatic Mixed Precision", text)))
    res["amp"] = amp  # what Lightning says it ran: ["16bit"] on a GPU (trainer=gpu: 16-mixed), ["bfloat16"] on a CPU
    res["notes"] = []
    if args.cpu_dry_run and "bfloat16" in amp:
        res["notes"].append("smoke: trainer=gpu's precision 16-mixed is not supported on a CPU; Lightning ran "
                            "bf16-mixed instead (the job still composes and trains)")
    return res


def throughput(args, out: Path) -> dict:
    if args.cpu_dry_run:
        argv = ["--crops", "32", "--batch", "2", "--steps", "1", "--backbone", "tiny", "--device", "cpu"]
    else:
        argv = ["--crops", "224", "--batch", "64", "--steps", str(args.train_steps), "--backbone", args.backbone,
                "--device", "cuda"]
    argv += ["--precision", "32", "bf16"]
    a = train_throughput.parse_args(argv)
    rows = train_throughput.run(a)
    return {"argv": argv, "baseline": train_throughput.BASELINE, "rows": rows,
            "markdown": train_throughput.describe(train_throughput.table(rows), a)}


def latency_step(args, out: Path) -> dict:
    if args.cpu_dry_run:
        argv = ["--quick", "--devices", "cpu"]
    else:
        argv = ["--sizes", "224", "--devices", "cuda", "cpu", "--backbone", args.backbone]
    a = latency.parse_args(argv)
    rows = latency.run(a)
    return {"argv": argv, "baseline": latency.BASELINE,
            "rows": [{"crop": list(crop), "device": dev, **{k: (None if v is None else {"p50_ms": v[0], "p90_ms": v[1]})
                                                      for k, v in r.items()}} for crop, dev, r in rows],
            "markdown": latency.describe(latency.table(rows), a)}


def data_step(args, out: Path) -> dict:
    if args.cpu_dry_run:
        argv = ["--quick", "--device", "cpu"]
    else:
        argv = ["--device", "cuda", "--workers", str(min(8, os.cpu_count() or 2))]
    if args.data_root:
        argv += ["--root", str(args.data_root)]
    with tempfile.TemporaryDirectory() as tmp:
        a = data_pipeline.parse_args([*argv, "--cache-dir", tmp])
        result = data_pipeline.run(a)
    return {"argv": argv, "baseline": data_pipeline.BASELINE, **result,
            "markdown": data_pipeline.describe(data_pipeline.table(result), a, result)}


RUNNERS: dict[str, Callable[[argparse.Namespace, Path], dict]] = {
    "smoke": smoke, "throughput": throughput, "latency": latency_step, "data": data_step}


# ------------------------------------------------------------------------------------------------ report


def summary_line(name: str, step: dict) -> str:
    if step["status"] != "ok":
        return step.get("error", "")
    r = step.get("result", {})
    if name == "smoke":
        f = r.get("test_fused_all") or {}
        if "median_position_m" in f:
            return (f"stage 3 test median {f['median_position_m']:.3f} m / {f['median_orientation_deg']:.1f}° "
                    f"({r['numbers']} finite numbers)")
        return f"{r.get('numbers')} finite numbers in {r.get('metrics')}"
    if name == "throughput":
        return "; ".join(f"{'fp32' if x['precision'] == '32' else x['precision']}: stage 1 {x['stage1']:.1f}, "
                         f"stage 3 {x['stage3']:.1f} samples/s" for x in r.get("rows", []))
    if name == "latency":
        return "; ".join(f"{x['device']} network {x['network']['p50_ms']:.1f} ms" for x in r.get("rows", [])
                         if x.get("network"))
    if name == "data":
        rows = r.get("rows", [])
        return "; ".join(f"{x['key']} {x['full']:.0f} samples/s" for x in rows)
    return ""


def markdown(report: dict) -> str:
    head = "GPU check" + (" (CPU dry run)" if report["dry_run"] else "")
    lines = ["| step | status | wall s | summary |", "|---|---|---|---|"]
    for name, s in report["steps"].items():
        summ = summary_line(name, s).replace("|", "\\|").replace("\n", " ")
        lines.append(f"| {name} | {s['status']} | {s.get('wall_s', 0):.1f} | {summ} |")
    body = [f"Device {report['device']}; output `{report['out']}`; "
            f"{'all steps ok' if report['ok'] else 'FAILED: ' + ', '.join(report['failed'])}.",
            "", "\n".join(lines)]
    if report["notes"]:
        body += ["", *[f"- {n}" for n in report["notes"]]]
    text = section(head, "\n".join(body), report["command"], report["machine"]).replace("## ", "# ", 1)
    for name, s in report["steps"].items():
        text += f"\n## {TITLES[name]}\n\n"
        if s["status"] != "ok":
            text += f"**{s['status']}** after {s.get('wall_s', 0):.1f} s: `{s.get('error', '')}`\n"
        elif name == "smoke":
            r = s["result"]
            text += (f"`{r['command']}`: every stage wrote its metrics; stage three `{r['metrics']}` holds "
                     f"{r['numbers']} numbers, all finite. {summary_line(name, s)}.\n")
            text += "".join(f"\n- {n}\n" for n in r.get("notes", []))
        else:
            text += s["result"]["markdown"]
    return text


def write_report(report: dict, out: Path) -> None:
    failed = [n for n, s in report["steps"].items() if s["status"] != "ok"]
    report["failed"] = failed
    report["ok"] = not failed and all(s["status"] == "ok" for s in report["steps"].values())
    write_json(out / "gpu_check.json", report)
    write_text(out / "gpu_check.md", markdown(report))


# ------------------------------------------------------------------------------------------------ main


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="output folder (default gpu-check-<date>)")
    ap.add_argument("--cpu-dry-run", action="store_true", help="every step on the CPU, tiny sizes (about a minute)")
    ap.add_argument("--only", nargs="+", choices=STEPS, default=None, help="run these steps only (default: all)")
    ap.add_argument("--backbone", default="efficientnet_lite0",
                    help="the dual-stream backbone of the throughput and latency steps (the paper's: googlenet)")
    ap.add_argument("--train-steps", type=int, default=10, help="timed training steps per throughput row")
    ap.add_argument("--data-root", type=Path, default=None,
                    help="a 7-Scenes-layout folder for the smoke job and the data step (default: rendered)")
    ap.add_argument("--smoke-timeout", type=int, default=360, help="seconds the smoke job may take")
    args = ap.parse_args(argv)
    args.out = args.out or Path(f"gpu-check-{date.today().isoformat()}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if not args.cpu_dry_run and not torch.cuda.is_available():
        print(NO_GPU, file=sys.stderr)
        return 2
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    mline = machine()
    report = {"command": command_line("gpu_check.py", argv), "date": date.today().isoformat(), "machine": mline,
              "dry_run": bool(args.cpu_dry_run), "device": "cpu" if args.cpu_dry_run else torch.cuda.get_device_name(0),
              "out": str(out), "notes": [], "steps": {}}
    if args.cpu_dry_run:
        report["notes"].append("CPU dry run: tiny sizes on the CPU; the numbers say nothing about a GPU")
    print(f"GPU check{' (CPU dry run)' if args.cpu_dry_run else ''}\nMachine: {mline}\n", flush=True)
    t_all = time.perf_counter()
    for name in [s for s in STEPS if s in (args.only or STEPS)]:
        print(f"[gpu_check] {name} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        try:
            step = {"status": "ok", "result": RUNNERS[name](args, out)}
        except Exception as e:  # recorded; the other steps still run
            step = {"status": "failed", "error": f"{type(e).__name__}: {e}",
                    "traceback": traceback.format_exc(limit=8)}
        step["wall_s"] = time.perf_counter() - t0
        report["steps"][name] = step
        report["notes"] += [n for n in step.get("result", {}).get("notes", []) if n not in report["notes"]]
        report["wall_s"] = time.perf_counter() - t_all
        print(f"[gpu_check] {name}: {step['status']} in {step['wall_s']:.1f}s"
              + (f": {step['error']}" if step["status"] != "ok" else ""), file=sys.stderr, flush=True)
        write_report(report, out)
    print(f"\n{summary_table(report)}\n\nwrote {out / 'gpu_check.json'} and {out / 'gpu_check.md'}")
    return 0 if report["ok"] else 1


def summary_table(report: dict) -> str:
    return "\n".join(f"{n:<11} {s['status']:<7} {s['wall_s']:6.1f}s  {summary_line(n, s)}"
                     for n, s in report["steps"].items())


if __name__ == "__main__":
    sys.exit(main())
