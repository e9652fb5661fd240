"""``./dev``: system-library detection and the install stamp, called repeatedly as root and as another user.

The script runs on a copy of the project files with a stand-in virtual environment: its ``python`` runs the
system ``python3`` except for ``-m pip`` (logged, not run), its ``vio`` echoes its arguments, and ``apt-get`` /
``sudo`` on the PATH are stand-ins that log their call and fail. So a test sees every install the script would
start, nothing is installed, and another user needs no access to the project's real environment.
"""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SYSTEM_PATH = "/usr/local/bin:/usr/bin:/bin:/usr/sbin:/sbin"
NOBODY = 65534
REPEATS = 20


def _script(path: Path, text: str) -> None:
    path.write_text(text)
    path.chmod(0o755)


@pytest.fixture
def project():
    """A world-readable copy of ``dev`` + ``pyproject.toml``, a stand-in venv and stand-in apt-get/sudo."""
    base = Path(tempfile.mkdtemp(prefix="vio-dev-test-"))
    base.chmod(0o755)  # another user must reach it (pytest's tmp_path is private to the user)
    proj, venv, fake = base / "proj", base / "venv", base / "fakebin"
    for d in (proj, venv / "bin", fake):
        d.mkdir(parents=True)
    shutil.copy2(ROOT / "dev", proj / "dev")
    shutil.copy2(ROOT / "pyproject.toml", proj / "pyproject.toml")
    log = base / "calls.log"
    log.touch()
    log.chmod(0o666)
    _script(venv / "bin" / "python", f"""#!/bin/sh
if [ "$1" = "-m" ] && [ "$2" = "pip" ]; then echo "pip $*" >> {log}; exit 0; fi
exec python3 "$@"
""")
    _script(venv / "bin" / "vio", '#!/bin/sh\necho "vio-standin $*"\n')
    for name in ("apt-get", "sudo"):
        _script(fake / name, f'#!/bin/sh\necho "{name} $*" >> {log}\nexit 1\n')
    yield {"proj": proj, "venv": venv, "fake": fake, "log": log, "base": base}
    shutil.rmtree(base, ignore_errors=True)


def _env(p: dict, **extra: str) -> dict[str, str]:
    env = {"PATH": f"{p['fake']}:{SYSTEM_PATH}", "HOME": str(p["base"]), "VIO_VENV": str(p["venv"]),
           "LANG": "C.UTF-8"}
    env.update(extra)
    return env


def _dev(p: dict, *args: str, user: int | None = None, **env: str) -> subprocess.CompletedProcess:
    cmd = [str(p["proj"] / "dev"), *args]
    if user is not None:
        cmd = ["setpriv", f"--reuid={user}", f"--regid={user}", "--clear-groups", *cmd]
    return subprocess.run(cmd, env=_env(p, **env), capture_output=True, text=True, timeout=120)


def _calls(p: dict) -> list[str]:
    return p["log"].read_text().splitlines()


def _can_switch_user() -> bool:
    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        return False
    r = subprocess.run(["setpriv", f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups", "python3", "-c", ""],
                       env={"PATH": SYSTEM_PATH}, capture_output=True)
    return r.returncode == 0


def _first_setup(p: dict) -> None:
    r = _dev(p, "setup")
    assert r.returncode == 0, r.stderr
    assert "installing vio" in r.stdout
    assert [c.split()[:4] for c in _calls(p)] == [["pip", "-m", "pip", "install"]] * 2
    p["log"].write_text("")


def _repeat_version(p: dict, user: int | None) -> None:
    want = "vio-standin --version\n"
    for i in range(REPEATS):
        r = _dev(p, "vio", "--version", user=user)
        assert (r.returncode, r.stdout, r.stderr) == (0, want, ""), f"call {i + 1} of {REPEATS}"
    assert _calls(p) == [], "nothing is missing: no apt-get, no sudo, no pip"


def test_repeated_calls_as_root_install_nothing(project):
    if os.geteuid() != 0:
        pytest.skip("needs root")
    _first_setup(project)
    _repeat_version(project, None)


def test_repeated_calls_as_another_user_never_refuse(project):
    if os.geteuid() != 0:
        _first_setup(project)  # this user is already not root
        _repeat_version(project, None)
        return
    if not _can_switch_user():
        pytest.skip("cannot run python3 as another user (setpriv)")
    _first_setup(project)
    _repeat_version(project, NOBODY)


def test_missing_library_root_installs_it(project):
    if os.geteuid() != 0:
        pytest.skip("needs root")
    _first_setup(project)
    r = _dev(project, "vio", "--version", VIO_SYSTEM_LIBS="libvio-test-absent.so.7:vio-test-pkg libgomp.so.1:libgomp1")
    assert r.returncode == 1  # the stand-in apt-get fails, and that stops the set-up
    assert "installing system packages: vio-test-pkg" in r.stdout
    assert "apt-get could not install: vio-test-pkg" in r.stderr
    assert _calls(project) == ["apt-get update -qq"]


def test_missing_library_other_user_names_the_package(project):
    user = None if os.geteuid() != 0 else NOBODY
    if user is not None and not _can_switch_user():
        pytest.skip("cannot run python3 as another user (setpriv)")
    _first_setup(project)
    r = _dev(project, "vio", "--version", user=user,
             VIO_SYSTEM_LIBS="libvio-test-absent.so.7:vio-test-pkg libgomp.so.1:libgomp1")
    assert r.returncode == 1
    assert "sudo apt-get install vio-test-pkg" in r.stderr and "libgomp1" not in r.stderr
    assert _calls(project) == []


def test_reinstall_only_when_pyproject_changes(project):
    _first_setup(project)
    # a checkout touching the file's time is no change
    os.utime(project["proj"] / "pyproject.toml")
    assert _dev(project, "setup").returncode == 0 and _calls(project) == []
    with open(project["proj"] / "pyproject.toml", "a") as fh:
        fh.write("\n# changed\n")
    r = _dev(project, "setup")
    assert r.returncode == 0 and "installing vio" in r.stdout and len(_calls(project)) == 2
    project["log"].write_text("")
    assert _dev(project, "setup").returncode == 0 and _calls(project) == []


def test_empty_stamp_is_kept_without_network(project):
    """A stamp without a hash (the file-time rule) counts as current when pyproject.toml is older."""
    stamp = project["venv"] / ".vio-installed"
    stamp.touch()
    old = (project["proj"] / "pyproject.toml").stat().st_mtime - 10
    os.utime(project["proj"] / "pyproject.toml", (old, old))
    r = _dev(project, "setup")
    assert r.returncode == 0 and _calls(project) == []
    assert stamp.read_text().split()[1] == str(project["proj"])


def test_script_is_executable_in_the_repository():
    assert os.stat(ROOT / "dev").st_mode & stat.S_IXUSR
