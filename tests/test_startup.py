"""Start-up and installation (issue 13): the command line loads nothing heavy for
commands that do not need it, and Vantage runs from a read-only install with no writable
home or cache (what a systemd unit with ``User=vantage`` and a venv under /opt gives)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "numba", "scipy", "pymavlink", "mavsdk", "textual", "zenoh", "networkx", "cryptography", "rclpy",
         "mcap")


def _loaded_after(code: str) -> list[str]:
    probe = (f"import sys\n{code}\n"
             f"print(' '.join(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r}))))")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return r.stdout.split()


@pytest.mark.slow
def test_help_and_scenes_load_no_heavy_library():
    """`vantage --help` and `vantage scenes` build the whole parser (every subcommand) and
    import none of numpy, numba, scipy, pymavlink, mavsdk, textual, zenoh..."""
    code = ("from vantage.cli import build_parser\n"
            "import contextlib, io\n"
            "p = build_parser()\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    for argv in (['--help'], ['sim', '--help'], ['serve', '--help'], ['console', '--help']):\n"
            "        try:\n"
            "            p.parse_args(argv)\n"
            "        except SystemExit:\n"
            "            pass\n"
            "    from vantage.cli import main\n"
            "    main(['scenes'])")
    assert _loaded_after(code) == []
    # and the probe can see a heavy import when there is one
    assert _loaded_after("import planner; planner.get_planner('approx')") != []


def test_every_builtin_planner_is_named_without_importing_it():
    from planner import BUILTIN, planner_names

    assert sorted(BUILTIN) == planner_names()


def _installed_venv(tmp_path: Path) -> Path:
    """A new venv with Vantage installed into it from this checkout (not editable; its
    dependencies seen through a .pth to this interpreter's site-packages, so nothing is
    downloaded)."""
    import sysconfig

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    site = next((venv / "lib").glob("python3.*/site-packages"))
    (site / "_vantage_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    # from a copy of the sources: building in the checkout would leave build/ in it
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info",
                                                             "__pycache__", ".pytest_cache", ".hypothesis"))
    r = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--no-deps", str(src)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return venv


@pytest.mark.slow
def test_vantage_runs_from_a_read_only_install_with_no_writable_home_or_cache(tmp_path):
    """Installed into a venv that is then read-only (a read-only bind mount: root ignores
    file modes), HOME and the temporary folder read-only too, as a systemd unit with
    User=vantage and a venv under /opt gives: the console script's --help, plan demo-2d
    and serve work."""
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        pytest.skip("needs root and unshare(1) for private mount and network namespaces")
    venv = _installed_venv(tmp_path)
    home, tmp = tmp_path / "home", tmp_path / "tmp"
    home.mkdir()
    tmp.mkdir()
    out = tmp_path / "out"
    out.mkdir()
    journal = tmp_path / "var" / "journal.sqlite"
    journal.parent.mkdir()
    vantage = venv / "bin" / "vantage"
    script = tmp_path / "run.sh"
    script.write_text(f"""set -e
ip link set lo up
for d in {venv} {home} {tmp}; do mount --bind "$d" "$d"; mount -o remount,ro,bind "$d"; done
touch {venv}/probe 2>/dev/null && {{ echo "the venv is writable"; exit 9; }}
cd {home}
export HOME={home} TMPDIR={tmp}
unset XDG_CACHE_HOME NUMBA_CACHE_DIR VANTAGE_CACHE_DIR PYTHONPATH
"{venv}/bin/python" -c "import planner; assert planner.__file__.startswith('{venv}'), planner.__file__"
"{vantage}" --help > {out}/help.out 2>&1 || {{ cat {out}/help.out >&2; exit 3; }}
echo HELP-OK
"{vantage}" plan demo-2d
"{vantage}" serve --journal {journal} > {out}/serve.out 2>&1 &
pid=$!
for i in $(seq 1 900); do grep -q "listening on" {out}/serve.out 2>/dev/null && break; sleep 0.2; done
cat {out}/serve.out
kill $pid
wait $pid || true
""")
    # its own mount namespace (the read-only mounts) and network namespace (port 7447 free)
    r = subprocess.run(["unshare", "-m", "-n", "sh", str(script)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    assert "HELP-OK" in r.stdout
    assert "utility    0.4844" in r.stdout, r.stdout  # the same plan as ever
    for line in r.stderr.splitlines():  # wherever the kernels are cached, it is not the install or HOME
        if "cache:" in line:
            assert str(venv) not in line and str(home) not in line, line
    assert "vantage serve: listening on tcp/127.0.0.1:7447" in r.stdout, r.stdout


@pytest.mark.slow
def test_with_nowhere_writable_the_kernels_compile_in_the_process():
    """No cache folder can be written at all (every candidate is under /proc, which not
    even root can write): the compiled engine still plans, its kernels compiled in the
    process (the free search's: the smallest family, a few seconds), and says so."""
    import json

    code = ("import tempfile\n"
            "tempfile.tempdir = '/proc'\n"
            "from vantage.cli import main\n"
            "raise SystemExit(main(['plan', 'paper-corridors', '--engine', 'compiled', '--json']))")
    env = {**os.environ, "NUMBA_CACHE_DIR": "/proc/vantage", "VANTAGE_CACHE_DIR": "/proc/vantage",
           "XDG_CACHE_HOME": "/proc/vantage", "HOME": "/proc/vantage"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout)["stats"]["engine"] == "compiled"
    assert "compiling the planner's kernels" in r.stderr and "nowhere writable" in r.stderr, r.stderr


@pytest.mark.slow
def test_a_first_small_plan_does_not_wait_for_the_compiler(tmp_path):
    """`vantage plan` on a cold cache: a small scene is planned by the Python engine (and
    says so), the same plan bit for bit as the compiled engine's."""
    import json

    from mission.scenes import load_scene
    from planner import plan_scene

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "empty-cache")}
    r = subprocess.run([sys.executable, "-m", "vantage", "plan", "demo-2d", "--json"], capture_output=True, text=True,
                       timeout=300, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    cold = json.loads(r.stdout)
    assert cold["algorithm"] == "approx" and cold["stats"]["engine"] == "python", cold["stats"]
    assert "planned with the Python engine" in r.stderr and "compiling" not in r.stderr
    compiled = plan_scene(load_scene("demo-2d"), "approx")
    assert compiled.stats["engine"] == "compiled"
    assert [list(c) for c in compiled.cells] == cold["path"]
    assert (compiled.utility, compiled.risk, compiled.reward) == (cold["utility"], cold["risk"], cold["reward"])
    # with the kernel in the cache, "auto" is the compiled engine
    auto = plan_scene(load_scene("demo-2d"), "approx", engine="auto")
    assert auto.stats["engine"] == "compiled"


@pytest.mark.slow
def test_a_warm_small_plan_does_not_load_numba(tmp_path):
    """With the kernels in the cache, a one-shot `vantage plan` of a small scene still runs
    the Python engine: loading numba into the process (~0.5 s) would take longer than the
    search. The same plan as `--engine compiled`, which does load the kernels."""
    import json

    from planner.warmup import ensure

    ensure("free")  # in the suite's own cache folder: built once for every test process
    env = dict(os.environ)
    code = ("import json, sys\n"
            "from vantage.cli import main\n"
            "rc = main(sys.argv[1:])\n"
            "print(json.dumps({'numba': 'numba' in sys.modules}), file=sys.stderr)\n"
            "raise SystemExit(rc)")
    runs = {}
    for engine in ("auto", "compiled"):
        r = subprocess.run([sys.executable, "-c", code, "plan", "demo-2d", "--json", "--engine", engine],
                           capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
        assert r.returncode == 0, r.stderr
        runs[engine] = (json.loads(r.stdout), json.loads(r.stderr.strip().splitlines()[-1]))
        assert "compiling" not in r.stderr and "planned with the Python engine" not in r.stderr, r.stderr
    (auto, auto_modules), (compiled, compiled_modules) = runs["auto"], runs["compiled"]
    assert auto["stats"]["engine"] == "python" and "faster than loading" in auto["stats"]["engine_reason"]
    assert not auto_modules["numba"]
    assert compiled["stats"]["engine"] == "compiled" and compiled_modules["numba"]
    for key in ("path", "utility", "risk", "reward"):
        assert auto[key] == compiled[key], key
