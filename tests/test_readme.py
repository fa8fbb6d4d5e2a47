"""The README's and docs' commands work as written after the set-up, their links resolve, the config table names
the keys a user changes, and the pages speak of the project, not of how it was made."""

from __future__ import annotations

import configparser
import re
import shlex
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from btrl.config_checks import check_overrides
from btrl.train import CPU_RUN_TIME

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
PAGES = {p.relative_to(ROOT).as_posix(): p.read_text()
         for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "results" / "README.md"]}
# Commands a README block may start with, besides the console scripts and make targets checked below.
TOOLS = {"tensorboard", "jupyter", "python", "source", "pip", "wandb"}


def code_commands(text: str) -> list[str]:
    """Every command line of a page's ```bash blocks (continuations joined, comments dropped)."""
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].split(" # ")[0].strip()
            if line and not line.startswith("#"):
                commands.append(line)
    return commands


def program(command: str) -> tuple[str, list[str]]:
    words = shlex.split(command)
    while words and re.fullmatch(r"[A-Z_]+=\S*", words[0]):  # BTRL_RESULTS=... jupyter lab ...
        words = words[1:]
    return words[0], words[1:]


def console_scripts() -> set[str]:
    parser = configparser.ConfigParser()
    parser.read(ROOT / "setup.cfg")
    lines = parser["options.entry_points"]["console_scripts"].strip().splitlines()
    return {line.split("=")[0].strip() for line in lines}


@pytest.mark.parametrize("page", sorted(PAGES))
def test_every_command_runs_from_the_project_root_after_set_up(page):
    scripts, targets = console_scripts(), set(re.findall(r"^([a-z][a-z-]*):", (ROOT / "Makefile").read_text(), re.M))
    commands = code_commands(PAGES[page])
    for command in commands:
        name, args = program(command)
        if name == "make":
            assert args[0] in targets, command
        elif name.startswith("btrl-"):
            assert name in scripts and (ROOT / ".venv" / "bin" / name).exists(), command
        else:
            assert name in TOOLS, f"{command!r}: {name} is neither a console script nor a known tool"
        for arg in args:  # files the command names exist in the repository
            if re.fullmatch(r"(benchmarks|notebooks|conf|src|tests)/[\w./-]+\.\w+", arg):
                assert (ROOT / arg).exists(), command


def test_the_readme_is_the_first_page():
    assert len(README.splitlines()) <= 250
    assert any(c.startswith("btrl-train") for c in code_commands(README))
    # The venv is put on PATH once, before the first bare command.
    assert README.index("source .venv/bin/activate") < README.index("\nbtrl-")
    # What a CPU run should look like: the README's round numbers are the data's.
    from btrl.analysis import learncheck, results

    random = learncheck.random_entry(results.load("random_baseline"), learncheck.TASK, "none")["mean"]
    assert f"scores about {round(random)}" in README
    assert f"{learncheck.PLATEAU[0]:.0f}–{learncheck.PLATEAU[1]:.0f}, the plateau" in README
    assert f"ends above {round(learncheck.GOAL * random, -1):.0f} (3× random)" in README


@pytest.mark.parametrize("page", sorted(PAGES))
def test_links_resolve_and_the_page_speaks_of_the_project(page):
    text, base = PAGES[page], (ROOT / page).parent
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
        if not re.match(r"[a-z]+://", target):
            assert (base / target).exists(), f"{page}: broken link {target}"
    for anchor_page, anchor in re.findall(r"\]\(([\w./-]+\.md)#([\w-]+)\)", text):
        headings = (base / anchor_page).read_text()
        slugs = {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
                 for h in re.findall(r"^#+ (.+)$", headings, flags=re.M)}
        assert anchor in slugs, f"{page}: no heading #{anchor} in {anchor_page}"
    history = re.findall(r"\b(?:session \d+|issue \d+|this session|#1\d\b|#[23]\d\b)", text, flags=re.I)
    assert not history, f"{page} speaks of how the project was made: {history}"
    assert "127.8" not in text and "42.6 ±" not in text  # one random baseline (100 episodes) and one goal


def test_the_report_is_cited_by_its_title_not_by_a_missing_file():
    assert "BTRL: Barlow Twins for Model-Based Reinforcement Learning" in README
    # Source and results files the pages name exist.
    for page, text in PAGES.items():
        pattern = r"`((?:src|conf|benchmarks|notebooks|tests|results)/[\w./-]+\.(?:py|yaml|ipynb|txt|md|json))`"
        for path in re.findall(pattern, text):
            assert (ROOT / path).exists(), f"{page}: {path}"


def test_one_time_for_experiment_cpu_everywhere():
    """The no-GPU hint, the README and conf/experiment/cpu.yaml say the same thing."""
    assert CPU_RUN_TIME in README and CPU_RUN_TIME in (ROOT / "conf" / "experiment" / "cpu.yaml").read_text()
    assert "about an hour" not in README and "~30 min" not in README
    assert "CPU_RUN_TIME" in (ROOT / "src" / "btrl" / "train.py").read_text().split("no GPU found")[1][:300]


def table_keys() -> set[str]:
    """Keys in the first column of docs/configuration.md's key table; `a.b` / `c` / `d` names a.b, a.c and a.d."""
    section = PAGES["docs/configuration.md"].split("## Keys")[1].split("\n## ")[0]
    keys = set()
    for cell in re.findall(r"^\| (.+?) \|", section, flags=re.M):
        names = re.findall(r"`([\w.<>=]+)`", cell)
        prefix = ""
        for name in names:
            name = name.split("=")[0]
            if "." in name:
                prefix = name.rsplit(".", 1)[0] + "."
                keys.add(name)
            else:
                keys.add(prefix + name)
    return keys


def test_config_table_names_the_keys_a_user_changes():
    cfg = OmegaConf.to_container(check_overrides([]))
    wanted = {"seed", "device", "resume"}
    for group in ("agent", "trainer", "env", "replay"):
        wanted |= {f"{group}.{k}" for k in cfg[group] if not k.startswith("_")}
    for name in ("evaluate", "checkpoint", "log_video", "collapse_watch"):
        wanted |= {f"callbacks.{name}.{k}" for k in cfg["callbacks"][name] if not k.startswith("_")}
    wanted |= {"model.free_nats", "model.deter", "behavior.horizon", "behavior.actor_entropy", "task.name",
               "background.mask"}
    missing = sorted(wanted - table_keys())
    assert not missing, f"keys missing from docs/configuration.md's key table: {missing}"
