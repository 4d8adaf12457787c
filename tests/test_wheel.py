"""peopleflow as an installed package: the wheel holds the code and every data file (the JSON
Schemas as peopleflow.schemas), and works from a fresh venv, from a folder outside the checkout."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from busutil import free_port, isolated_env

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "services" / "peopleflow"

# What a wheel is built from: the checkout without its venv, VCS data, caches and outputs.
_LEFT_OUT = {".venv", ".git", "build", "dist", "out", "peopleflow-demo", "__pycache__",
             ".pytest_cache", ".ruff_cache"}


def _source_copy(dst: Path) -> Path:
    """A copy of the checkout to build from: setuptools builds in the source folder (build/,
    egg-info), which must not be the checkout others are working in."""
    def ignore(folder: str, names: list[str]) -> set[str]:
        return {n for n in names if n in _LEFT_OUT or n.endswith(".egg-info")}
    shutil.copytree(REPO, dst, ignore=ignore)
    return dst


def _clean_env(**extra: str) -> dict[str, str]:
    """The environment of a user of the installed package: nothing pointing into the checkout
    (PYTHONPATH, the checkout's venv, the numba cache the test process may have set)."""
    env = isolated_env(f"tcp/127.0.0.1:{free_port()}")
    for key in ("PYTHONPATH", "VIRTUAL_ENV", "NUMBA_CACHE_DIR", "PYTHONHOME"):
        env.pop(key, None)
    env["PYTHONNOUSERSITE"] = "1"
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep)
                                  if not p.startswith(str(REPO)))
    env.update(extra)
    return env


def test_every_package_is_listed_in_pyproject():
    """pyproject.toml lists the packages (peopleflow.schemas lives outside services/): a new
    subpackage missing there would be missing from the wheel."""
    cfg = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]
    on_disk = {".".join(("peopleflow", *p.parent.relative_to(PACKAGE).parts))
               for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts}
    assert on_disk | {"peopleflow.schemas"} == set(cfg["packages"])
    assert cfg["package-dir"]["peopleflow.schemas"] == "schemas"
    assert (REPO / "schemas" / "__init__.py").is_file()


def test_schemas_come_from_the_package():
    from importlib.resources import files

    from peopleflow import messages
    on_disk = sorted(p.stem for p in (REPO / "schemas").glob("*.json"))
    assert list(messages.kinds()) == on_disk
    assert files("peopleflow.schemas").joinpath("scan.json").read_text(encoding="utf-8") == \
        (REPO / "schemas" / "scan.json").read_text(encoding="utf-8") == messages.schema("scan").text


def test_numba_cache_falls_back_to_the_user_cache(tmp_path, monkeypatch):
    from peopleflow import jit
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    local = Path(jit.cache_dir())
    assert local.parent == PACKAGE / "algorithms" / "__pycache__"  # the checkout is writable
    monkeypatch.setattr(jit, "_writable", lambda folder: False)  # as a root-owned site-packages
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert Path(jit.cache_dir()) == tmp_path / "xdg" / "peopleflow" / local.name
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert Path(jit.cache_dir()) == tmp_path / "home" / ".cache" / "peopleflow" / local.name


_PROBE = """
import json, os
from importlib.resources import files
import peopleflow
from peopleflow import jit, messages
jit.configure_cache()
import peopleflow.algorithms
print(json.dumps({"package": peopleflow.__file__, "schemas": str(files("peopleflow.schemas")),
                  "scan": str(files("peopleflow.schemas") / "scan.json"),
                  "kinds": list(messages.kinds()), "numba": os.environ["NUMBA_CACHE_DIR"]}))
"""


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_wheel_in_a_fresh_venv_runs_simulate_and_run(tmp_path):
    t0 = time.monotonic()
    wheels, venv, work = tmp_path / "wheels", tmp_path / "venv", tmp_path / "work"
    src = _source_copy(tmp_path / "src")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(wheels), str(src)],
                   check=True, cwd=tmp_path, env=_clean_env())
    (wheel,) = wheels.glob("peopleflow-*.whl")
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, env=_clean_env())
    py, cli = venv / "bin" / "python", venv / "bin" / "peopleflow"
    subprocess.run([str(py), "-m", "pip", "install", "--quiet", str(wheel)], check=True, cwd=tmp_path,
                   env=_clean_env())
    built = time.monotonic()

    work.mkdir()
    env = _clean_env()
    probe = subprocess.run([str(py), "-c", _PROBE], cwd=work, env=env, capture_output=True, text=True)
    assert probe.returncode == 0, probe.stderr[-3000:]
    found = json.loads(probe.stdout)
    site_packages = venv.resolve() / "lib"
    for key in ("package", "schemas", "scan", "numba"):
        path = Path(found[key]).resolve()
        assert path.is_relative_to(site_packages), f"{key} at {path}, not in the venv"
        assert not path.is_relative_to(REPO), f"{key} read from the checkout: {path}"
    assert Path(found["scan"]).is_file()
    assert found["kinds"] == sorted(p.stem for p in (REPO / "schemas").glob("*.json"))

    r = subprocess.run([str(cli), "simulate", "hall", "--duration", "20", "--out", "sim", "--include-poses",
                        "--quiet"], cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    r = subprocess.run([str(cli), "run", "sim/site.toml", "--out", "out", "--fast"], cwd=work, env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = list(csv.reader((work / "out" / "tracks.csv").open(encoding="utf-8")))
    assert len(rows) > 1, "twenty seconds of the hall have people in them"
    assert (work / "out" / "capture.mcap").stat().st_size > 0
    # the kernels were compiled once and cached in the venv (its site-packages is writable)
    assert any(Path(found["numba"]).rglob("*.nbi"))
    print(f"wheel + venv {built - t0:.0f} s, simulate + run {time.monotonic() - built:.0f} s")
