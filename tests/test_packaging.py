"""The base install works without extras: every import is declared, optional ones fail with one line.

A real base install (fresh venv, non-editable, no extras) is checked by `scripts/check_plain_install.sh` in CI; these
tests check the rules that make it work, in the full environment.
"""

from __future__ import annotations

import ast
import functools
import importlib.metadata
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import tomllib

from cinedub_diffusers.utils.import_utils import (
    EXTRAS,
    MissingExtraError,
    import_optional,
    require_extra,
    require_tracker,
)

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "cinedub_diffusers"
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
OWN_MODULES = {"cinedub_diffusers", "benchmarks", "_helpers", "_media_corpus", "conftest"}
OWN_MODULES |= {path.stem for path in (ROOT / "training").glob("*.py")}  # the scripts' sibling harness.py


def _requirement_name(requirement: str) -> str:
    return re.split(r"[<>=!~;\[ ]", requirement, maxsplit=1)[0].lower().replace("_", "-")


BASE = {_requirement_name(r) for r in PYPROJECT["project"]["dependencies"]}
EXTRA_REQUIREMENTS = {
    extra: {_requirement_name(r) for r in requirements}
    for extra, requirements in PYPROJECT["project"]["optional-dependencies"].items()
}


@functools.cache
def _providers() -> dict[str, list[str]]:
    """Top-level module -> the installed distributions that provide it (a scan of every installed one: once)."""
    return importlib.metadata.packages_distributions()


def _distribution(module: str) -> str:
    """The installed distribution (normalised name) that provides top-level `module`."""
    names = _providers().get(module)
    assert names, f"no installed distribution provides `{module}`"
    return names[0].lower().replace("_", "-")


def _plain_imports(path: Path) -> set[str]:
    """Top-level names of every `import x` / `from x import` in a file (module or function level)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names - set(sys.stdlib_module_names) - OWN_MODULES


def _optional_imports(path: Path) -> set[str]:
    """Top-level names given to `import_optional("x...")` in a file."""
    return {m.split(".")[0] for m in re.findall(r'import_optional\(\s*"([\w.]+)"', path.read_text())}


def test_every_plain_import_in_the_package_and_scripts_is_a_base_dependency():
    files = [*PACKAGE.rglob("*.py"), *(ROOT / "training").glob("*.py"), *(ROOT / "conversion").glob("*.py")]
    undeclared = {}
    for path in files:
        for module in _plain_imports(path):
            if _distribution(module) not in BASE:
                undeclared.setdefault(module, []).append(str(path.relative_to(ROOT)))
    assert not undeclared, f"imported without import_optional, but not in [project] dependencies: {undeclared}"


def test_every_optional_import_belongs_to_a_declared_extra():
    optional = set().union(*(_optional_imports(p) for p in PACKAGE.rglob("*.py")))
    assert optional, "no import_optional call found"
    for module in optional:
        extra = next((name for name, modules in EXTRAS.items() if module in modules), None)
        if extra is None:
            continue  # a package of its own (wandb): the message names `pip install <it>`
        assert _distribution(module) in EXTRA_REQUIREMENTS[extra], f"{module} is not in the [{extra}] extra"


def test_the_extras_table_matches_pyproject():
    for extra, modules in EXTRAS.items():
        declared = {_distribution(module) for module in modules}
        assert declared <= EXTRA_REQUIREMENTS[extra], f"[{extra}]: {declared - EXTRA_REQUIREMENTS[extra]} undeclared"


def test_a_missing_optional_package_names_itself_and_the_pip_line():
    with pytest.raises(MissingExtraError) as caught:
        import_optional("cinedub_no_such_package", extra="eval", why="a test")
    assert str(caught.value) == (
        'cinedub_no_such_package is not installed (a test needs it): pip install "cinedub-diffusers[eval]"'
    )
    assert caught.value.name == "cinedub_no_such_package"


def test_a_broken_installed_package_is_not_reported_as_missing(tmp_path, monkeypatch):
    (tmp_path / "cinedub_broken_pkg.py").write_text("import cinedub_no_such_dependency\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ModuleNotFoundError) as caught:
        import_optional("cinedub_broken_pkg", extra="eval")
    assert not isinstance(caught.value, MissingExtraError)


def test_require_extra_and_require_tracker_pass_in_the_full_environment():
    require_extra("eval")
    require_tracker("tensorboard")
    require_tracker("none")
    with pytest.raises(KeyError, match="unknown extra"):
        require_extra("nope")


# A child interpreter in which the [eval] and [train] packages cannot be imported: the base install, as the code
# sees it (the packages stay installed for the rest of the suite).
_BLOCKER = textwrap.dedent(
    """
    import importlib.abc, sys
    BLOCKED = set({blocked!r})
    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
            return None
    sys.meta_path.insert(0, Block())
    import importlib.util
    _find_spec = importlib.util.find_spec
    importlib.util.find_spec = lambda name, *a: None if name.split(".")[0] in BLOCKED else _find_spec(name, *a)
    """
)


def _run_without_extras(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    blocked = sorted({*EXTRAS["eval"], *EXTRAS["train"], "wandb"})
    (tmp_path / "sitecustomize.py").write_text(_BLOCKER.format(blocked=blocked))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)


def test_without_extras_the_cli_helps_and_evaluate_exits_1_with_one_line(tmp_path):
    help_run = _run_without_extras(tmp_path, "-m", "cinedub_diffusers.cli", "--help")
    assert help_run.returncode == 0, help_run.stderr
    assert "evaluate" in help_run.stdout and "dub" in help_run.stdout
    (tmp_path / "gen").mkdir()
    run = _run_without_extras(
        tmp_path, "-m", "cinedub_diffusers.cli", "evaluate", "--generated", "gen", "--manifest", "m.jsonl"
    )
    assert run.returncode == 1
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1, run.stderr
    assert lines[0].startswith("error: jiwer, meeteval, word2number")
    assert lines[0].endswith('(cinedub evaluate needs them): pip install "cinedub-diffusers[eval]"')


def test_without_extras_the_evaluation_package_imports_and_a_metric_says_what_to_install(tmp_path):
    code = (
        "from cinedub_diffusers.evaluation import normalise_text\n"
        "from cinedub_diffusers.evaluation.wer import clip_wer\n"
        "try:\n"
        "    normalise_text('two apples')\n"
        "except ImportError as e:\n"
        "    print(e)\n"
        "try:\n"
        "    clip_wer('a', 'b')\n"
        "except ImportError as e:\n"
        "    print(e)\n"
    )
    run = _run_without_extras(tmp_path, "-c", code)
    assert run.returncode == 0, run.stderr
    assert run.stdout.splitlines() == [
        'word2number is not installed: pip install "cinedub-diffusers[eval]"',
        'jiwer is not installed (WER needs it): pip install "cinedub-diffusers[eval]"',
    ]


@pytest.mark.parametrize(
    ("report_to", "expected"),
    [
        (
            "tensorboard",
            "error: tensorboard is not installed (--report_to tensorboard needs it): "
            'pip install "cinedub-diffusers[train]"',
        ),
        ("wandb", "error: wandb is not installed (--report_to wandb needs it): pip install wandb"),
    ],
)
def test_a_training_script_without_its_tracker_exits_1_with_one_line(tmp_path, report_to, expected):
    script = ROOT / "training" / "train_vae.py"
    run = _run_without_extras(
        tmp_path,
        str(script),
        "--train_data",
        str(tmp_path),
        "--output_dir",
        str(tmp_path / "out"),
        "--report_to",
        report_to,
        "--max_train_steps",
        "1",
    )
    assert run.returncode == 1, run.stderr
    assert run.stderr.strip().splitlines() == [expected]
    assert not (tmp_path / "out").exists()
