"""The CPU matrix: the float32 kernels other processors run, emulated on this one, and the training-outcome tests
run under each setting.

A trained model's numbers move with the kernels the processor runs and with the thread count: ATen's vectorised
kernels (chosen by ``ATEN_CPU_CAPABILITY``: default, avx2, avx512 where the CPU has it), oneDNN's convolutions
(chosen by ``ONEDNN_MAX_CPU_ISA``; ``SSE41`` stands for an older or smaller processor) and the threads
(``OMP_NUM_THREADS`` 1 and 2). MKL's instruction setting (``MKL_ENABLE_INSTRUCTIONS``) changes none of the results
here, so it is not a row. Every test marked ``training_outcome`` asserts a bound on what training reaches; this
script runs those tests under every setting, collects what each measured, and exits 1 if any bound fails under
any setting (CI runs it).

    python bench/cpu_matrix.py                           # run, print the measured spread
    python bench/cpu_matrix.py --write docs/cpu-matrix.md
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: The variables that choose kernels and threads: a plain run has none of them set.
CPU_VARIABLES = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def plain_environment() -> dict[str, str]:
    """This process's environment without the variables that choose kernels and threads (what a plain run gets)."""
    return {key: value for key, value in os.environ.items() if key not in CPU_VARIABLES}


@dataclass(frozen=True)
class CpuSetting:
    """One row of the matrix: which kernels run, on how many threads."""

    kernels: str  # ATEN_CPU_CAPABILITY: default, avx2 or avx512
    onednn: str  # ONEDNN_MAX_CPU_ISA: "native" (unset: the CPU's best) or SSE41
    threads: int

    @property
    def name(self) -> str:
        return f"aten-{self.kernels}/onednn-{self.onednn.lower()}/{self.threads}t"

    def environment(self) -> dict[str, str]:
        """The process environment that selects these kernels (the parent's, with this setting's variables)."""
        env = plain_environment()
        env.update({"ATEN_CPU_CAPABILITY": self.kernels, "OMP_NUM_THREADS": str(self.threads), "MKL_NUM_THREADS": str(self.threads)})
        if self.onednn != "native":
            env["ONEDNN_MAX_CPU_ISA"] = self.onednn
        return env


def native_kernels() -> str:
    """The best ATen capability of this CPU (what a run with no setting gets)."""
    probe = "import torch; print(torch.backends.cpu.get_cpu_capability())"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True,
                          env=plain_environment()).stdout.strip().lower()


def matrix() -> list[CpuSetting]:
    """Every setting this CPU can emulate; the first is what a plain run here gets (the reference)."""
    best = native_kernels()
    kernels = [best, *[k for k in ("default", "avx2", "avx512") if k != best and k in _CAPABLE[best]]]
    settings = [CpuSetting(k, isa, t) for k in kernels for isa in ("native", "SSE41") for t in (2, 1)]
    return settings


#: Which ATen capabilities a CPU of each best capability can run.
_CAPABLE = {"default": ("default",), "avx2": ("default", "avx2"), "avx512": ("default", "avx2", "avx512"),
            "zvector": ("default", "zvector"), "sve256": ("default", "sve256")}  # fmt: skip


def machine() -> str:
    """The processor, as people name it, and its cores."""
    model = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        names = [line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines() if line.startswith("model name")]
        model = names[0] if names else model
    return f"{model}, {os.cpu_count()} cores"


def run_tests(setting: CpuSetting, outcomes: Path, selection: str) -> tuple[CpuSetting, int, str, float]:
    env = setting.environment() | {"DEFLOW_OUTCOMES": str(outcomes), "DEFLOW_CPU_SETTING": setting.name}
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "pytest", "-m", selection, "-q", "-p", "no:cacheprovider", "-p", "no:xdist"],
                          cwd=REPO, env=env, capture_output=True, text=True)
    return setting, done.returncode, done.stdout[-3000:] + done.stderr[-2000:], time.monotonic() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--write", type=Path, help="write the measured spread as Markdown here (docs/cpu-matrix.md)")
    parser.add_argument("--parallel", type=int, default=2, help="settings run at a time (results do not depend on it)")
    parser.add_argument("--select", default="training_outcome", help="pytest -m expression of the tests to run")
    args = parser.parse_args()
    settings = matrix()
    with tempfile.TemporaryDirectory(prefix="deflow-cpu-matrix-") as folder:
        outcomes = Path(folder) / "outcomes.jsonl"
        outcomes.touch()
        with ThreadPoolExecutor(args.parallel) as pool:
            results = list(pool.map(lambda s: run_tests(s, outcomes, args.select), settings))
        rows = [json.loads(line) for line in outcomes.read_text().splitlines() if line.strip()]
    failed = [(s, out) for s, code, out, _ in results if code != 0]
    for setting, code, _, seconds in results:
        print(f"{setting.name:32s} {'passed' if code == 0 else f'FAILED (exit {code})'} in {seconds:.0f} s")
    table = spread_table(rows, settings)
    print("\n".join(table))
    if args.write:
        args.write.write_text(document(table, settings))
        print(f"wrote {args.write}")
    for setting, out in failed:
        print(f"\n--- {setting.name} ---\n{out}", file=sys.stderr)
    return 1 if failed else 0


def spread_table(rows: list[dict[str, object]], settings: list[CpuSetting]) -> list[str]:
    """One line per measured outcome: its value under each setting, the range, and the test's bound."""
    lines = ["| test: outcome | " + " | ".join(s.name for s in settings) + " | range | bound |",
             "|---" * (len(settings) + 3) + "|"]
    keys = sorted({(str(r["test"]), str(r["outcome"])) for r in rows})
    for test, outcome in keys:
        mine = {str(r["setting"]): r for r in rows if (r["test"], r["outcome"]) == (test, outcome)}
        values = [float(mine[s.name]["value"]) for s in settings if s.name in mine]  # type: ignore[arg-type]
        cells = [f"{float(mine[s.name]['value']):.4f}" if s.name in mine else "–" for s in settings]  # type: ignore[arg-type]
        bound = next(iter(mine.values()))
        lines.append(f"| `{test}`: {outcome} | " + " | ".join(cells) +
                     f" | {min(values):.4f}–{max(values):.4f} | {bound['relation']} {float(bound['bound']):.4f} |")  # type: ignore[arg-type]
    return lines


def document(table: list[str], settings: list[CpuSetting]) -> str:
    return "\n".join([
        "# Training outcomes over the CPU matrix (generated)",
        "",
        f"Written by `python bench/cpu_matrix.py --write docs/cpu-matrix.md` on {machine()}, {time.strftime('%Y-%m-%d')}; "
        "CI runs the same matrix and fails when a bound fails under any setting. Each column is one setting: ATen's "
        "kernels (`ATEN_CPU_CAPABILITY`), oneDNN's (`ONEDNN_MAX_CPU_ISA`; native: unset), threads. The first column is "
        "what a plain run here gets. docs/robustness.md says why these rows and how each bound's margin is set.",
        "",
        *table,
        "",
    ])


if __name__ == "__main__":
    sys.exit(main())
