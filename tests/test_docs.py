"""
The documentation quotes its numbers from the committed outputs: every interval on a page must be
one that a generated table holds, every study time one row of ``docs/timings.csv``, and the
benchmark and cost figures must follow from the benchmark CSVs. Also the README's limits and its
example, and the policies that ``sb3_maml.metadqn`` exports.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
# The folders of generated outputs (CSVs, PNGs, tables.md written by the example scripts).
DATA_FOLDERS = (
    "baselines",
    "benchmark",
    "budget",
    "figures",
    "payoff",
    "results",
    "results-100dbm",
    "results-10dev",
    "search",
)
NUMBER = r"[+\-−]?\d[\d,]*(?:\.\d+)?"
# An interval as the pages quote it, also where a line break falls inside it.
INTERVAL = re.compile(rf"({NUMBER})\s+\[\s*({NUMBER}),\s+({NUMBER})\s*\]")
MINUTES = re.compile(r"(\d+(?:\.\d+)?)(?: to (\d+(?:\.\d+)?))?\s+min(?:utes)?\b")


def pages() -> list[Path]:
    """README.md and every hand-written page of the site (not the generated files of the data folders)."""
    site = [path for path in sorted(DOCS.rglob("*.md")) if path.relative_to(DOCS).parts[0] not in (*DATA_FOLDERS, "_build")]
    return [ROOT / "README.md", *site]


def number(text: str) -> float:
    return float(text.replace("−", "-").replace(",", "").replace("+", ""))


def decimals(text: str) -> int:
    return len(text.split(".")[1]) if "." in text else 0


def generated_intervals() -> list[tuple[float, float, float]]:
    """Every ``mean [low, high]`` of the generated tables and benchmark outputs."""
    found = []
    for folder in DATA_FOLDERS:
        for path in (DOCS / folder).rglob("*"):
            if path.suffix in (".md", ".txt") and "runs" not in path.relative_to(DOCS).parts:
                found += [tuple(number(group) for group in match.groups()) for match in INTERVAL.finditer(path.read_text())]
    return found


def unmatched_intervals(text: str, sources: list[tuple[float, float, float]]) -> list[str]:
    """The intervals quoted in ``text`` that no source rounds to, at the precision quoted."""
    unmatched = []
    for match in INTERVAL.finditer(text):
        quoted = [number(group) for group in match.groups()]
        tolerance = [0.5 * 10.0 ** -decimals(group) + 1e-9 for group in match.groups()]
        if not any(all(abs(s - q) <= t for s, q, t in zip(source, quoted, tolerance, strict=True)) for source in sources):
            unmatched.append(match.group(0))
    return unmatched


@pytest.fixture(scope="module")
def sources() -> list[tuple[float, float, float]]:
    return generated_intervals()


def test_every_quoted_interval_is_in_a_generated_table(sources):
    quoted = sum(len(INTERVAL.findall(path.read_text())) for path in pages())
    assert quoted > 300, f"only {quoted} intervals found on the pages: the pattern no longer matches them"
    problems = {str(path.relative_to(ROOT)): unmatched_intervals(path.read_text(), sources) for path in pages()}
    assert not {page: bad for page, bad in problems.items() if bad}


def test_a_changed_interval_is_caught(sources):
    text = (DOCS / "results.md").read_text()
    assert "−1293 [−1427, −1159]" in text
    assert unmatched_intervals(text, sources) == []
    assert unmatched_intervals(text.replace("−1293 [−1427, −1159]", "−1303 [−1427, −1159]", 1), sources) == [
        "−1303 [−1427, −1159]"
    ]


def known_minutes() -> set[float]:
    """Study times: docs/timings.csv, the budget figure's per-run times, and the benchmarks' wall clocks."""
    ledger = pd.read_csv(DOCS / "timings.csv")
    assert ledger[["machine", "date", "command"]].notna().all().all(), "every timing needs its machine, date and command"
    assert ledger["date"].str.fullmatch(r"\d{4}-\d{2}-\d{2}").all()
    known = set(ledger["minutes"].round(1))
    runs = pd.read_csv(DOCS / "budget" / "budget_times.csv")
    for _, group in runs.groupby(["method", "steps"]):
        minutes = group["seconds"] / 60
        # formatted as budget/tables.md formats them (round half up on the printed decimal, not numpy's half-even)
        known |= {float(f"{value:.1f}") for value in (minutes.min(), minutes.max(), minutes.mean())}
        known.add(float(round(minutes.mean())))
    for name in ("benchmark.txt", "per_worker.txt", "adaptation.txt"):
        for clock in re.findall(r"wall clock (\d+):\d+\.\d+", (DOCS / "benchmark" / name).read_text()):
            known.add(float(clock))
    for path in (DOCS / "examples").glob("*.txt"):  # the page examples' CPU times, whole and per phase
        for seconds in re.findall(r"^# [\w -]+: CPU time ([\d.]+) s", path.read_text(), re.MULTILINE):
            known.add(float(f"{float(seconds) / 60:.1f}"))
    return known


def test_every_quoted_study_time_is_a_recorded_measurement():
    known = known_minutes()
    unknown = {}
    for path in pages():
        for match in MINUTES.finditer(path.read_text()):
            values = [number(group) for group in match.groups() if group is not None]
            missing = [value for value in values if value not in known]
            if missing:
                unknown.setdefault(str(path.relative_to(ROOT)), []).append(match.group(0))
    assert not unknown, f"times quoted without a row in docs/timings.csv: {unknown}"


def main_job_times() -> tuple[str, str, str]:
    """The main job's minutes (a range where its runs differ), with the venv and the installs, and the date."""
    ledger = pd.read_csv(DOCS / "timings.csv")
    quoted = []
    for name in (
        "quick preset from a fresh clone (main job)",
        "quick preset from a fresh clone, with the venv and the installs",
    ):
        runs = ledger[ledger["measurement"].str.startswith(name)]
        assert len(runs) >= 1 and runs["date"].nunique() == 1, name
        assert runs["machine"].str.startswith("idle 2-core machine").all(), "the README says idle 2-core machine"
        low, high = runs["minutes"].min(), runs["minutes"].max()
        quoted.append((f"{low:.1f}" if low == high else f"{low:.1f} to {high:.1f}", runs["date"].iloc[0]))
    (main, date), (installs, installs_date) = quoted
    assert date == installs_date, "one set of runs"
    return main, installs, date


def test_the_main_job_time_is_quoted_with_its_machine_and_date():
    """The README, the quick start and the presets table quote the main job's time as docs/timings.csv has it."""
    main, installs, date = main_job_times()
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert (
        f"took {main} minutes on an idle 2-core machine ({date}), {installs} minutes with the venv and the installs" in readme
    )
    quickstart = " ".join((DOCS / "guide" / "quickstart.md").read_text().split())
    assert f"took {main} minutes on an idle 2-core machine ({date}," in quickstart
    assert f"{installs} minutes with the venv and the installs" in quickstart
    reproduce = (DOCS / "guide" / "reproduce.md").read_text()
    assert f"| {main} min (two runs from a fresh clone, idle machine, {date}) |" in reproduce
    # the ledger's command for the main job is the README's
    ledger = pd.read_csv(DOCS / "timings.csv").set_index("measurement")["command"]
    main_job, _ = map(one_line, readme_commands())
    assert ledger["quick preset from a fresh clone, with the venv and the installs"] == main_job


def medians(name: str) -> pd.DataFrame:
    return (
        pd.read_csv(DOCS / "benchmark" / name).groupby("threads")[["dqn_steps_per_s", "metadqn_steps_per_s", "ratio"]].median()
    )


def paper_epoch_seconds(name: str) -> float:
    return float(re.search(r"one paper meta-epoch .*?: ([\d.]+) s", (DOCS / "benchmark" / name).read_text()).group(1))


def test_the_benchmark_table_matches_its_csvs():
    two_runs, one_worker = medians("benchmark.csv"), medians("per_worker.csv")
    dqn = sorted([two_runs.loc[1, "dqn_steps_per_s"], one_worker.loc[1, "dqn_steps_per_s"]])
    meta = sorted([two_runs.loc[1, "metadqn_steps_per_s"], one_worker.loc[1, "metadqn_steps_per_s"]])
    # benchmark.txt prints the median of the paired ratios, as the table quotes it.
    ratio_1 = {f"{two_runs.loc[1, 'ratio']:.2f}", f"{one_worker.loc[1, 'ratio']:.2f}"}
    assert len(ratio_1) == 1
    row_1 = (
        f"| 1 | {dqn[0]:.0f} to {dqn[1]:.0f} | {meta[0]:,.0f} to {meta[1]:,.0f} | {ratio_1.pop()} | "
        f"{paper_epoch_seconds('per_worker.txt'):.1f} s |"
    )
    row_2 = (
        f"| 2 | {two_runs.loc[2, 'dqn_steps_per_s']:.0f} | {two_runs.loc[2, 'metadqn_steps_per_s']:,.0f} | "
        f"{two_runs.loc[2, 'ratio']:.2f} | {paper_epoch_seconds('benchmark.txt'):.1f} s |"
    )
    page = (DOCS / "guide" / "benchmarks.md").read_text()
    assert row_1 in page and row_2 in page
    for path in pages():  # one-thread rates of other code or other runs must not come back
        assert not re.search(r"1,339|1,064", path.read_text()), path


def test_the_adaptation_benchmark_table_matches_its_output():
    text = (DOCS / "benchmark" / "adaptation.txt").read_text().split("# another run")[0]
    page = (DOCS / "guide" / "benchmarks.md").read_text()
    for threads, sb3, batched, speedup in re.findall(
        r"(\d) thread\(s\): SB3 DQN one after another ([\d.]+) s, batched ([\d.]+) s, speed-up ([\d.]+)", text
    ):
        assert f"| {threads} | {float(sb3):.0f} s | {float(batched):.0f} s | {speedup} |" in page


def test_the_lone_against_batched_figures_match_their_outputs():
    page = (DOCS / "guide" / "benchmarks.md").read_text()
    section = page.split("## Lone against batched learners")[1].split("\n## ")[0]
    folder = DOCS / "benchmark" / "lone-vs-batched"
    comparison = (folder / "comparison.md").read_text()
    same, total = re.search(r"All: (\d+) of (\d+) evaluations identical", comparison).groups()
    assert f"{same} of the {total} greedy evaluations are identical" in section
    rows = {
        (figure, method): (int(paired), int(identical))
        for figure, method, paired, identical in re.findall(r"\| (\w+\.csv) \| (.+?) \| (\d+) \| (\d+) \|", comparison)
    }
    assert (
        rows[("adaptation.csv", "MetaDQN (paper's FOMAML)")]
        == rows[("adaptation.csv", "MetaDQN (Reptile, ε=0.5)")]
        == (66, 66)
    )
    assert rows[("convergence.csv", "MetaDQN (paper's FOMAML)")] == (8, 7) and "7 of its 8 evaluations agree" in section
    assert rows[("adaptation.csv", "random init")] == (66, 54) and "agree in 54 of 66" in section
    assert all(identical == paired for (figure, method), (paired, identical) in rows.items()
               if figure == "meta_train_reward.csv" and method.startswith("MetaDQN (paper's FOMAML)"))  # fmt: skip
    # The ratios quoted are those of the timings' rows.
    timings = pd.read_csv(DOCS / "timings.csv").set_index("measurement")["minutes"]
    wall = (
        timings["quick preset from an empty run folder: lone learners"]
        / timings["quick preset from an empty run folder: batched learners"]
    )
    cpu = timings["quick preset CPU time: lone learners"] / timings["quick preset CPU time: batched learners"]
    assert f"{wall:.1f} times faster ({cpu:.1f} times in CPU time)" in section


def test_long_run_costs_follow_from_the_per_worker_times():
    epoch_s = paper_epoch_seconds("per_worker.txt")
    dqn_rate = medians("per_worker.csv").loc[1, "dqn_steps_per_s"]
    paper_steps = 500 * 6 * (50 + 5) * 100
    fomaml_h = 500 * epoch_s / 3600
    fomaml_100_h = fomaml_h * (100 + 5) / (50 + 5)
    dqn_h = paper_steps / dqn_rate / 3600
    both_cores_h = 500 * paper_epoch_seconds("benchmark.txt") / 3600
    per_seed = [fomaml_h, fomaml_100_h, fomaml_h, fomaml_h, fomaml_h / 2, dqn_h, dqn_h / 2]
    total = 5 * sum(per_seed)
    long_runs = (DOCS / "guide" / "long_runs.md").read_text()
    benchmarks = (DOCS / "guide" / "benchmarks.md").read_text()
    assert f"about {round(total, -1):.0f} core-hours" in long_runs
    for hours, core_hours in zip(per_seed, [23, 44, 23, 23, 11, 58, 29], strict=True):
        assert f"| {hours + 1e-9:.1f} | {core_hours} |" in long_runs
        assert round(5 * hours) == core_hours
    assert f"about {fomaml_h + 1e-9:.1f} hours" in benchmarks and f"about {dqn_h:.1f} hours" in benchmarks
    assert f"about {both_cores_h:.1f} hours on both cores" in benchmarks
    assert f"at {dqn_rate:.0f} steps/s" in benchmarks
    # The budget figure's 16.5 M point: its 3 arms with 2 seeds each, scaled from their 720,000-step runs.
    runs = pd.read_csv(DOCS / "budget" / "budget_times.csv")
    scale = paper_steps / 720_000
    meta_h = runs[runs["steps"] == 720_000].groupby("method")["seconds"].mean() * scale / 3600
    ledger = pd.read_csv(DOCS / "timings.csv").set_index("measurement")["minutes"]
    batched_3_seeds_h = ledger["budget figure point 2: the multi-task DQN's 3 seeds in one batched job"] * scale / 60
    # The multi-task DQN's 2 seeds: one batched job (about 2/3 of the 3-seed job), or 2 lone runs.
    low, high = 2 * meta_h.sum() + 2 / 3 * batched_3_seeds_h, 2 * meta_h.sum() + 2 * dqn_h
    assert (5 * round(low / 5), 5 * round(high / 5)) == (35, 45)
    assert (round(dqn_h), round(batched_3_seeds_h)) == (12, 20)  # "its longest job ... takes 12 to 20 hours"
    assert "takes 12 to 20 hours" in (DOCS / "results.md").read_text()
    assert f"scales to about {batched_3_seeds_h:.0f} hours at 16.5 M steps" in long_runs
    for text in (long_runs, (DOCS / "results.md").read_text()):
        assert "35 to 45 core-hours" in text


def test_the_paper_budget_is_one_number():
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        from uav_study.study import PAPER_STEPS, PRESETS
    finally:
        sys.path.remove(str(ROOT / "examples"))
    assert PAPER_STEPS == 16_500_000 == PRESETS["budget"]["budget_steps"][-1]
    text = "\n".join(path.read_text() for path in pages())
    assert "16.5 M" in text
    assert not re.search(r"(?<![\d.])15 ?M\b", text), "the paper's budget is 16.5 M steps with 50 shots"


def test_search_trial_counts_match_the_trials_csv():
    page = (DOCS / "guide" / "payoff.md").read_text()
    counts = {}
    for family in ("uav", "nav"):
        states = pd.read_csv(DOCS / "payoff" / "search" / f"{family}_trials.csv")["state"].value_counts()
        counts[family] = (len(states.index), int(states.sum()), int(states.get("COMPLETE", 0)), int(states.get("PRUNED", 0)))
        counts[family] = (*counts[family], int(states.get("FAIL", 0)))
    _, uav_total, uav_complete, uav_pruned, uav_failed = counts["uav"]
    _, nav_total, nav_complete, nav_pruned, nav_failed = counts["nav"]
    assert (
        f"The UAV search ran {uav_total} trials\n({uav_complete} completed, {uav_pruned} pruned, and {uav_failed} that failed"
        in page
    )
    assert nav_failed == 0 and f"navigation search {nav_total} ({nav_complete} completed, {nav_pruned} pruned)" in page


HISTORY = re.compile(
    r"\b(?=[0-9a-f]*\d)(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}\b|we aimed for|some of my|is being measured|earlier version"
    r"|docs/algorithm\.md|the new default|default now|before this option existed"
    # how the site was made or checked, where it should say what the software does
    r"|CI runs|tests? (?:holds?|checks?) (?:this|it)|the test suite checks|test_docs\.py fails|an earlier run"
    r"|session's end",
    re.IGNORECASE,
)


def test_user_facing_text_has_no_history():
    found = {}
    # the pages, and the files they show as written: the study times table and the benchmark outputs
    shown_files = [DOCS / "timings.csv", *sorted((DOCS / "benchmark").glob("*.txt"))]
    for path in [*pages(), *shown_files]:
        hits = [match.group(0) for match in HISTORY.finditer(path.read_text())]
        if hits:
            found[str(path.relative_to(ROOT))] = hits
    assert not found


def readme_commands() -> list[str]:
    """The README's blocks that start from a fresh venv (the main job, the tests), as written."""
    return re.findall(r"```bash\n(python3 -m venv .*?)\n```", (ROOT / "README.md").read_text(), re.DOTALL)


def one_line(command: str) -> str:
    """A command split over lines with backslashes, as one line."""
    return re.sub(r" \\\n\s*", " ", command)


def test_readme_limits_and_commands():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 160  # a README that reads in a few screens
    main_job, tests = map(one_line, readme_commands())
    assert "\n" not in main_job and "\n" not in tests, "one command each"
    assert 'pip install -e ".[plots]" && python examples/reproduce_paper.py --preset quick --out runs/quick' in main_job
    assert 'pip install -e ".[tests]" && OMP_NUM_THREADS=1 python -m pytest -q -n 2 -m "not slow"' in tests
    quickstart = (DOCS / "guide" / "quickstart.md").read_text()
    assert all(block in quickstart for block in readme_commands()), "the quick start quotes the README's commands"
    # The headline finding and its figure come before the install instructions.
    assert readme.index("![") < readme.index("## Install")


def test_the_extras_table_lists_what_setup_cfg_installs():
    """Every extra's row on the install page names its packages as setup.cfg lists them, in order."""
    import configparser

    config = configparser.ConfigParser()
    config.read(ROOT / "setup.cfg")
    extras = config["options.extras_require"]
    page = (DOCS / "guide" / "install.md").read_text()
    for extra, requirements in extras.items():
        wanted = [re.split(r"[<>=!~;\[ ]", line.strip())[0] for line in requirements.splitlines() if line.strip()]
        row = re.search(rf"^\| `{extra}` \| ([^|]*) \|", page, re.MULTILINE)
        assert row, f"no row for the {extra} extra"
        assert [name.strip() for name in row.group(1).split(":")[0].split(",")] == wanted, extra


@pytest.mark.timeout(600)
def test_the_main_job_imports_nothing_beyond_the_plots_extra():
    """Import everything reproduce_paper.py imports, and check that no module of another extra comes in."""
    code = (
        "import sys; sys.path.insert(0, 'examples'); sys.argv = ['reproduce_paper.py', '--help']\n"
        "import runpy\n"
        "try:\n    runpy.run_path('examples/reproduce_paper.py', run_name='__main__')\n"
        "except SystemExit:\n    pass\n"
        "import uav_study.report\n"
        "print('MODULES', ' '.join(sorted({name.split('.')[0] for name in sys.modules})))"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True, timeout=500)
    imported = set(result.stdout.split("MODULES")[-1].split())
    assert {"uav_study", "sb3_maml", "tqdm"} <= imported
    assert not imported & {"rl_zoo3", "optuna", "ray", "pytest", "sphinx"}


def page_examples():
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import page_examples
    finally:
        sys.path.remove(str(ROOT / "examples"))
    return page_examples


EXAMPLES = ("quickstart", "readme", "metadqn")


def labels(output: str) -> list[str]:
    """The lines of an example's output with every number masked: what the tests' tiny budgets must also print."""
    return [" ".join(re.sub(NUMBER, "#", line).split()) for line in output.splitlines()]


@pytest.mark.timeout(600)
@pytest.mark.parametrize("name", EXAMPLES)
def test_the_page_examples_run(name):
    """Each page's example as written, with its budgets cut down (the real ones take minutes), prints the committed lines."""
    examples = page_examples()
    small = examples.small_code(name)
    if name == "readme":
        assert 'for task in paper_tasks(5, "test")' in small and "set_task(task)" in small
    stdout, _ = examples.run(small, timeout=500)
    committed, _ = examples.read(name)
    assert labels(stdout) == labels(committed)


def idle_adaptation_seconds() -> float:
    """One of the adaptation benchmark's 55 SB3 runs (30 episodes and their greedy evaluations) at one thread."""
    text = (DOCS / "benchmark" / "adaptation.txt").read_text()
    return float(re.search(r"1 thread\(s\): SB3 DQN one after another ([\d.]+) s", text).group(1)) / 55


@pytest.mark.parametrize("name", EXAMPLES)
def test_the_pages_quote_their_examples_output_and_time(name):
    """The output a page shows is what its example printed at its real budget, and the times it quotes are that run's."""
    examples = page_examples()
    committed, cpu = examples.read(name)
    assert examples.quoted_output(name) == committed
    section = " ".join(examples.section(name).split())
    assert len(examples.code(name).splitlines()) <= (30 if name == "quickstart" else 60)
    minutes = {phase: f"{seconds / 60:.1f}" for phase, seconds in cpu.items()}
    if name == "quickstart":
        seconds = {phase: f"{value:.0f} s" for phase, value in cpu.items()}
        assert (
            f"in {seconds['total']} of CPU time on one core ({seconds['training']} for the meta-training, "
            f"{seconds['adaptation']} for the 20 adaptations" in section
        )
    if name == "readme":  # the training, and one adaptation of 30 episodes with its greedy evaluation
        per_task = f"{cpu['adaptation'] / 11:.1f} s per test task"
        assert f"after {minutes['training']} minutes of CPU time for the training and {per_task}" in section
        assert f"an adaptation takes {idle_adaptation_seconds():.1f} s" in section
        returns = [number(value) for value in re.findall(rf"({NUMBER})$", committed, re.MULTILINE)]
        assert len(returns) == 11 and f"{np.mean(returns):.1f} on average".replace("-", "−") in section
    if name == "metadqn":
        assert f"{minutes['total']} minutes of CPU time" in section
        assert f"plain DQN runs at {medians('per_worker.csv').loc[1, 'dqn_steps_per_s']:.0f} steps/s" in section
        assert f"with its evaluation takes {idle_adaptation_seconds():.1f} s" in section
        for phase in ("training", "multi-task DQN training", "adaptation"):
            assert f"{minutes[phase]}" in section, phase


def test_the_uav_examples_quote_the_payoff_studys_seed_spread():
    """The UAV examples' configuration is the payoff study's UAV winner: its 5 seeds say how much their output varies."""
    runs = pd.read_csv(DOCS / "payoff" / "payoff.csv")
    runs = runs[(runs["setup"] == "UAV, 5 devices, -90 dBm") & (runs["episode"] == 30)]
    means = runs.groupby(["method", "seed"])["return"].mean()
    meta = means["MetaDQN (Optuna search: multi-task θ, then Reptile)"]
    gap = meta - means["multi-task DQN"]
    examples = page_examples()
    readme, metadqn = (" ".join(examples.section(name).split()) for name in ("readme", "metadqn"))
    assert f"from {meta.min():.1f} to {meta.max():.1f}".replace("-", "−") in readme
    assert f"from {gap.min():+.1f} to {gap.max():+.1f}".replace("-", "−") in metadqn


def test_the_quickstart_example_quotes_the_payoff_studys_navigation_runs():
    """The quick start's configuration is the payoff study's paper's MetaDQN on point navigation: its 5 seeds."""
    runs = pd.read_csv(DOCS / "payoff" / "payoff.csv")
    runs = runs[(runs["family"] == "nav") & (runs["episode"] == 10) & (runs["method"] == "MetaDQN (paper's FOMAML)")]
    per_seed = runs.groupby("seed")["return"].mean()
    quickstart = " ".join(page_examples().section("quickstart").split())
    assert f"from {per_seed.min():.1f} to {per_seed.max():.1f}".replace("-", "−") in quickstart


def test_metadqn_exports_the_policies_sb3s_dqn_exports():
    # An SB3 script's `from stable_baselines3.dqn import MultiInputPolicy` becomes
    # `from sb3_maml.metadqn import MultiInputPolicy`: the same classes, and the ones MetaDQN's aliases name.
    import stable_baselines3.dqn

    import sb3_maml.metadqn
    from sb3_maml import MetaDQN

    sb3_policies = sorted(set(stable_baselines3.dqn.__all__) - {"DQN"})
    assert sorted(set(sb3_maml.metadqn.__all__) - {"MetaDQN"}) == sb3_policies == sorted(MetaDQN.policy_aliases)
    for name in sb3_policies:
        assert getattr(sb3_maml.metadqn, name) is getattr(stable_baselines3.dqn, name) is MetaDQN.policy_aliases[name]


def test_generated_tables_hold_numbers():
    """Sanity of the checker's sources: every data folder with a tables.md contributes intervals."""
    for folder in ("results", "results-10dev", "results-100dbm", "budget"):
        assert INTERVAL.search((DOCS / folder / "tables.md").read_text()), folder
    assert np.isfinite(pd.read_csv(DOCS / "budget" / "budget_times.csv")["seconds"]).all()


def test_the_payoff_maps_cell_counts_match_its_cells_csv():
    """The payoff page's count of cells per comparison whose interval lies above or below zero is cells.csv's."""
    cells = pd.read_csv(DOCS / "payoff" / "map" / "cells.csv")
    cells = cells[cells["choice"] == "middle"]
    page = (DOCS / "guide" / "payoff.md").read_text()
    text = page[page.index("## The map") :]
    text = text[: text.index("\n## ")]
    rows = dict(re.findall(r"^\| ([^|]+?) \| (\d+ of \d+ \| \d+ of \d+) \|$", text, re.MULTILINE))
    assert set(rows) == set(cells["comparison"]), "the page's table must list every comparison of cells.csv"
    for comparison, group in cells.groupby("comparison"):
        n = len(group)
        above, below = (group["verdict"] == "+").sum(), (group["verdict"] == "-").sum()
        assert rows[comparison] == f"{above} of {n} | {below} of {n}", comparison
    verdict = cells[cells["comparison"].str.startswith("best MetaDQN minus the better start")]
    wins = int((verdict["verdict"] == "+").sum())
    cells_said = f"{wins} cell of {len(verdict)}" if wins == 1 else f"{wins} cells of {len(verdict)}"
    assert f"pays off for DQN in {cells_said}" in " ".join(text.split())
    # The page answers first: the verdict before the first section, then "What to use when", then the map.
    opening = " ".join(page[: page.index("\n## ")].split())
    assert f"in {wins} of {len(verdict)} cells" in opening
    assert page.index("\n## What to use when") < page.index("\n## The map")


# The widest code line that the site's pages show unwrapped at a window of 1280 px: the Read the Docs
# theme's content column holds 93 characters of its 12 px monospace font, and the formatter's 88 (SB3's
# own line length for its examples) leave room for wider fonts.
CODE_WIDTH = 88
# Characters that a typesetter puts where a command has ASCII: dashes for "--", typographic quotes.
TYPOGRAPHIC = "–—‘’“”"
COMMAND_START = re.compile(r"(python3?|pip|git|bash|sphinx-build|ruff|mypy|OMP_NUM_THREADS=\S+) ")


def fenced_blocks(text: str) -> list[tuple[str, str]]:
    """The (language, code) of every fenced block of a Markdown page."""
    return re.findall(r"^```(\w+)\n(.*?)^```$", text, re.MULTILINE | re.DOTALL)


def test_the_pages_code_lines_fit_the_page():
    """Every Python and shell line of the README and the pages fits the site's code width unwrapped."""
    wide = {}
    for path in pages():
        for language, code in fenced_blocks(path.read_text()):
            if language in ("python", "bash", "bibtex"):
                wide.update({(path.name, line): len(line) for line in code.splitlines() if len(line) > CODE_WIDTH})
    assert not wide, f"lines wider than {CODE_WIDTH} characters: {wide}"


def test_the_pages_python_blocks_are_formatted_at_the_code_width():
    """``ruff format --line-length 88`` leaves every Python block of the pages as it is (the quick start's excepted)."""
    ruff = [sys.executable, "-m", "ruff", "format", "--line-length", str(CODE_WIDTH)]
    sample = "```python\nx = dict(a=1,\n  b=2)\n```\n"
    probe = subprocess.run([*ruff, "--stdin-filename", "probe.md", "-"], input=sample, capture_output=True, text=True)
    if probe.returncode != 0 or probe.stdout == sample:
        pytest.skip("this ruff does not format the code blocks of Markdown files")
    paths = [str(path) for path in pages() if path.name != "quickstart.md"]  # written compactly: pyproject.toml
    result = subprocess.run([*ruff, "--check", "--diff", *paths], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The site, built as ``sphinx-build -b html docs OUT`` builds it (the docs extra)."""
    pytest.importorskip("sphinx")
    pytest.importorskip("myst_parser")
    out = tmp_path_factory.mktemp("site")
    command = [sys.executable, "-m", "sphinx", "-q", "-b", "html", str(DOCS), str(out)]
    subprocess.run(command, cwd=ROOT, check=True, timeout=600)
    return out


def site_pages(site: Path) -> dict[str, str]:
    """The HTML of every page of the built site (not the highlighted source listings of _modules/)."""
    return {
        str(path.relative_to(site)): path.read_text()
        for path in sorted(site.rglob("*.html"))
        if path.relative_to(site).parts[0] not in ("_modules", "_sources", "_static")
    }


def shown(fragment: str) -> str:
    """The text a browser shows for an HTML fragment."""
    import html

    return html.unescape(re.sub(r"<[^>]+>", "", fragment))


def code_blocks(page: str) -> list[tuple[str, str]]:
    """The (language, text) of every code block of a built page."""
    block = r'<div class="highlight-([\w+-]+) notranslate"><div class="highlight"><pre>(.*?)</pre>'
    blocks = re.findall(block, page, re.DOTALL)
    return [(language, shown(code)) for language, code in blocks]


def typeset_commands(page: str) -> list[str]:
    """The code, inline code and command-like table cells of a built page that hold a typographic dash or quote."""
    found = [code for _, code in code_blocks(page)]
    found += [shown(code) for code in re.findall(r"<code[^>]*>(.*?)</code>", page, re.DOTALL)]
    cells = map(shown, re.findall(r"<td[^>]*>(.*?)</td>", page, re.DOTALL))
    found += [cell for cell in cells if COMMAND_START.match(cell.strip())]
    found = [text.strip() for text in found if any(char in text for char in TYPOGRAPHIC)]
    # and an option in prose: a dash glued to a word, as "--preset" becomes when typeset
    prose = shown(re.sub(r"<pre>.*?</pre>", "", page, flags=re.DOTALL))
    return found + re.findall(r"(?<![\w.])[–—][A-Za-z][\w-]*", prose)


def test_the_commands_the_site_shows_paste_as_written(site):
    """No page shows a command with a typographic dash or quote where the shell needs ASCII."""
    pages_ = site_pages(site)
    assert len(pages_) > 20 and "guide/benchmarks.html" in pages_
    found = {name: hits for name, page in pages_.items() if (hits := typeset_commands(page))}
    assert not found
    # the study times table of the benchmarks page shows its commands (docs/timings.csv's) as written
    assert "python examples/reproduce_paper.py --preset quick --out runs/quick" in shown(pages_["guide/benchmarks.html"])


def test_the_sites_code_blocks_fit_the_page(site):
    """Every code block the site shows but its program outputs fits the code width, docstrings' examples included."""
    wide = {}
    for name, page in site_pages(site).items():
        for language, code in code_blocks(page):
            if language != "text":
                wide.update({(name, line): len(line) for line in code.splitlines() if len(line) > CODE_WIDTH})
    assert not wide, f"lines wider than {CODE_WIDTH} characters: {wide}"


def test_the_reference_links_the_types_of_sb3_gymnasium_torch_and_numpy(site):
    """The signatures' SB3, Gymnasium, PyTorch and NumPy types link to those projects' documentation."""
    pages_ = site_pages(site)
    links = set(re.findall(r'href="(https://[^"]+)"', pages_["modules/metadqn.html"] + pages_["modules/evaluation.html"]))
    links |= set(re.findall(r'href="(https://[^"]+)"', pages_["api/uav_aoi_env.html"] + pages_["api/sb3_maml.html"]))
    for wanted in (
        "https://stable-baselines3.readthedocs.io/en/master/modules/dqn.html#stable_baselines3.dqn.DQN",
        "https://stable-baselines3.readthedocs.io/en/master/guide/vec_envs.html#stable_baselines3.common.vec_env.VecEnv",
        "https://gymnasium.farama.org/api/env/#gymnasium.Env",
        "https://docs.pytorch.org/docs/stable/tensors.html#torch.Tensor",
        "https://numpy.org/doc/stable/reference/generated/numpy.ndarray.html#numpy.ndarray",
    ):
        assert wanted in links, wanted


def headroom_shares() -> dict[tuple[float, int], float]:
    """The payoff map's table of the best MetaDQN's lead as a share of the headroom: (goal range, k) to share."""
    text = (DOCS / "payoff" / "map" / "tables.md").read_text()
    table = text.split("### The best MetaDQN's lead over the better start as a share of the headroom")[1].split("###")[0]
    rows = [line.strip("| ").split(" | ") for line in table.splitlines() if re.match(r"\| \d", line)]
    header = re.findall(r"k = (\d+)", table)
    return {
        (float(row[0]), int(k)): float(cell) for row in rows for k, cell in zip(header, row[1:], strict=True) if cell != "—"
    }


def test_the_pages_share_of_the_headroom_is_the_maps_table():
    """The sentences that sum up the map's share table (index, the rule, "What to use when") say what it holds."""
    shares = headroom_shares()
    cells = pd.read_csv(DOCS / "payoff" / "map" / "cells.csv")
    cells = cells[cells["choice"] == "middle"].set_index(["comparison", "goal_range", "episode"])
    lead = cells.loc["best MetaDQN minus the better start (multi-task DQN or random init)"]
    headroom = cells.loc["task-aware minus the better start (the headroom)"]
    # the table is cells.csv's: a share wherever the headroom's interval lies above zero, the mean lead over it
    assert set(shares) == set(headroom.index[headroom["verdict"] == "+"])
    for cell, share in shares.items():
        assert f"{lead.loc[cell, 'mean'] / headroom.loc[cell, 'mean']:+.2f}" == f"{share:+.2f}", cell
    high = {cell: share for cell, share in shares.items() if share > 0.2}
    low = max(share for share in shares.values() if share <= 0.2)
    assert all(lead.loc[cell, "verdict"] == "0" for cell in high)  # "each with an interval that crosses zero"
    summary = (
        f"in the {len(shares)} cells where knowing the task is worth something, its mean lead is at most "
        f"{low:.2f} of that worth"
    )
    if high:
        summary += (
            f" in {len(shares) - len(high)}, and {min(high.values()):.2f} to {max(high.values()):.2f} of it in the "
            f"other {len(high)}, each with an interval that crosses zero"
        )
    index = " ".join((DOCS / "index.md").read_text().split())
    payoff = " ".join((DOCS / "guide" / "payoff.md").read_text().split())
    assert summary in index.lower()
    assert payoff.lower().count(summary) == 2, "the rule and step 4 of 'What to use when'"
    # the verdict's sentence on k <= 2, where the headroom is
    few = {cell: share for cell, share in shares.items() if cell[1] <= 2}
    exceptions = [cell for cell, share in few.items() if share > 0.2]
    if exceptions:
        (exception,) = exceptions
        others = max(share for cell, share in few.items() if cell != exception)
        assert (
            f"MetaDQN's lead is at most {others:.2f} of it in every cell but one ({few[exception]:.2f} of a headroom" in payoff
        )
        assert f"at r = {exception[0]:g} after {exception[1]} episode" in payoff
    else:
        assert f"MetaDQN's mean lead is at most {max(few.values()):.2f} of it" in payoff
    for path in pages():
        assert "about a fifth of what knowing the task" not in path.read_text(), path


def test_the_metadqn_page_puts_can_i_use_second():
    """As SB3's algorithm pages do: a short Notes list, then "Can I use?"; the internals have a page of their own."""
    page = (DOCS / "modules" / "metadqn.md").read_text()
    headings = re.findall(r"^## (.+)$", page, re.MULTILINE)
    assert headings[:3] == ["Notes", "Can I use?", "Example"], headings
    notes = page.split("## Notes\n")[1].split("\n## ")[0]
    assert len(notes.splitlines()) <= 20 and "{doc}`metadqn_internals`" in notes
    internals = (DOCS / "modules" / "metadqn_internals.md").read_text()
    assert internals.startswith("# How MetaDQN works\n")
    for section in ("One meta-epoch", "The two inner loops", "The fast path: lockstep lanes", "Saving"):
        assert f"\n## {section}\n" in internals and f"## {section}\n" not in page, section
    # U+274C is an emoji without a text glyph: an empty box where no emoji font is installed.
    for path in pages():
        assert "\u274c" not in path.read_text(), path


def test_the_install_page_starts_with_what_a_user_can_run():
    """Its first command installs from the repository (no dist/ that only a clone builds), and it says how to clone."""
    page = (DOCS / "guide" / "install.md").read_text()
    first = fenced_blocks(page)[0][1]
    assert "dist/" not in first and 'pip install "sb3-maml[zoo] @ git+$URL"' in first
    assert page.index("pip install torch") < page.index("git+$URL")  # torch first
    assert 'git clone "$URL" sb3-maml' in page
    for path in pages():
        assert "<this repository>" not in path.read_text() and "<repository URL>" not in path.read_text(), path


def test_the_payoff_pages_detectable_leads_are_the_maps_table():
    """The sentence on what 5 seeds can see gives the ranges of the map's table of detectable leads."""
    text = (DOCS / "payoff" / "map" / "tables.md").read_text()
    table = text.split("### What the seeds can detect where knowing the task is worth something")[1].split("###")[0]
    rows = [line.strip("| ").split(" | ") for line in table.splitlines() if re.match(r"\| \d", line)]
    cells = [(float(row[5]), float(row[6])) for row in rows if float(row[5]) > 0]  # a cell without spread detects all
    small = [cell for cell in cells if cell[1] <= 0.55]
    large = [cell for cell in cells if cell[1] > 0.55]
    said = (
        f"In {len(small)} of the cells with headroom, leads of {min(c[0] for c in small):.1f} to "
        f"{max(c[0] for c in small):.1f} would be found, {min(c[1] for c in small):.2f} to {max(c[1] for c in small):.2f} "
        f"of the headroom; in the {len(large)} widest cells"
    )
    page = " ".join((DOCS / "guide" / "payoff.md").read_text().split())
    assert said in page
    assert (
        f"it takes {min(c[0] for c in large):.1f} to {max(c[0] for c in large):.1f}, "
        f"{min(c[1] for c in large):.2f} to {max(c[1] for c in large):.2f} of the headroom" in page
    )
