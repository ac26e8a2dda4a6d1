"""What a fresh machine lacks: system libraries of the vendor SDKs, a display, and what CI installs.

The SDK tests simulate each import failure with a meta-path finder that raises what the real
import raises, so they hold whether or not ``libusb-1.0.so.0`` is on this machine; the OpenGL
tests run ``dlotk`` in a subprocess whose environment has no ``MUJOCO_GL`` and no display.
"""

from __future__ import annotations

import ctypes
import importlib.abc
import importlib.util
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType

import pytest

from dlotk.hw.base import HardwareError, require
from dlotk.hw.cameras import CameraConfig, RealSenseCamera
from dlotk.hw.limits import ArmLimits
from dlotk.hw.ur import URArm, URArmConfig
from dlotk.sim.config import WorkspaceBox
from tests.helpers import invoke, one_line_error

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE_RIG = ROOT / "datasets" / "rigs" / "example.toml"

# What the real imports raise on a machine that lacks the library (pyrealsense2 without
# libusb: the first; the others as ur_rtde's compiled modules fail to load).
NO_LIBUSB = "libusb-1.0.so.0: cannot open shared object file: No such file or directory"
NO_LIBRTDE = "librtde.so.1.6: cannot open shared object file: No such file or directory"
OLD_LIBSTDCXX = (
    "/lib/x86_64-linux-gnu/libstdc++.so.6: version `GLIBCXX_3.4.32' not found "
    "(required by /venv/lib/python3.11/site-packages/rtde_control.cpython-311-x86_64-linux-gnu.so)"
)
OTHER_PYTHON = (
    "/venv/site-packages/rtde_control.cpython-311-x86_64-linux-gnu.so: undefined symbol: _PyObject_Foo"
)


class _FailingImport(importlib.abc.MetaPathFinder):
    """Makes ``import <name>`` raise ``error``, as a compiled module that cannot load does."""

    def __init__(self, names: Sequence[str], error: BaseException) -> None:
        self.names = set(names)
        self.error = error

    def find_spec(self, fullname: str, path: object, target: ModuleType | None = None) -> None:
        if fullname in self.names:
            raise self.error
        return None


def _fail_import(monkeypatch: pytest.MonkeyPatch, names: Sequence[str], error: BaseException) -> None:
    for name in names:
        monkeypatch.delitem(sys.modules, name, raising=False)
    monkeypatch.setattr(sys, "meta_path", [_FailingImport(names, error), *sys.meta_path])


def _message(monkeypatch: pytest.MonkeyPatch, module: str, error: BaseException) -> str:
    _fail_import(monkeypatch, [module], error)
    with pytest.raises(HardwareError) as info:
        require(module, "the test")
    msg = str(info.value)
    assert "\n" not in msg, msg
    return msg


# --- the vendor SDKs: installed but unloadable -------------------------------------------------


def test_realsense_without_libusb_names_the_library_and_its_package(monkeypatch: pytest.MonkeyPatch) -> None:
    _fail_import(monkeypatch, ["pyrealsense2"], ImportError(NO_LIBUSB))
    with pytest.raises(HardwareError) as info:
        RealSenseCamera("top", CameraConfig()).connect()
    msg = str(info.value)
    assert "\n" not in msg
    assert "'pyrealsense2'" in msg and "installed but cannot load" in msg and "libusb-1.0.so.0" in msg
    assert "apt-get install libusb-1.0-0" in msg
    assert "not installed" not in msg and "dlotk[hardware]" not in msg


def test_the_real_pyrealsense2_on_a_machine_without_libusb(monkeypatch: pytest.MonkeyPatch) -> None:
    # The unsimulated case, where it can happen: a fresh machine before `.ci/system-deps`.
    try:
        ctypes.CDLL("libusb-1.0.so.0")
    except OSError:
        pass
    else:
        pytest.skip("libusb-1.0.so.0 is installed here; the simulated tests cover the message")
    if importlib.util.find_spec("pyrealsense2") is None:
        pytest.skip("pyrealsense2 is not installed")
    monkeypatch.delitem(sys.modules, "pyrealsense2", raising=False)
    with pytest.raises(
        HardwareError,
        match=r"installed but cannot load libusb-1\.0\.so\.0; install it with: apt-get install libusb-1\.0-0",
    ):
        require("pyrealsense2", "the RealSense camera")


def test_rig_dry_run_without_libusb_says_which_library_is_missing(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    _fail_import(monkeypatch, ["pyrealsense2"], ImportError(NO_LIBUSB))
    result = invoke(
        "run",
        "--rig",
        str(EXAMPLE_RIG),
        "--target",
        "straight",
        "--cases",
        "1",
        "--dry-run",
        "--out",
        str(tmp_path / "dry"),
    )
    one_line_error(result, "cannot load libusb-1.0.so.0; install it with: apt-get install libusb-1.0-0")


def test_ur_driver_import_failures_say_what_is_wrong(monkeypatch: pytest.MonkeyPatch) -> None:
    msg = _message(monkeypatch, "rtde_control", ImportError(NO_LIBRTDE))
    assert (
        "installed but cannot load librtde.so.1.6" in msg and "pip install --force-reinstall ur_rtde" in msg
    )
    msg = _message(monkeypatch, "rtde_control", ImportError(OLD_LIBSTDCXX))
    assert "installed but" in msg and "GLIBCXX_3.4.32" in msg and "libstdc++.so.6" in msg
    msg = _message(monkeypatch, "rtde_control", ImportError(OTHER_PYTHON))
    assert "undefined symbol" in msg and "pip install --force-reinstall ur_rtde" in msg
    # Through the driver, as `dlotk run` meets it.
    _fail_import(monkeypatch, ["rtde_control"], ImportError(NO_LIBRTDE))
    cfg = URArmConfig(host="192.0.2.1", base_pose=(0.5, -0.1, 0.0))
    limits = ArmLimits(WorkspaceBox(x=(-0.40, -0.05), y=(-0.20, 0.20)))
    with pytest.raises(
        HardwareError, match=r"the UR driver needs .*'rtde_control'.*cannot load librtde\.so\.1\.6"
    ):
        URArm("left", cfg, limits, 1.0 / 30.0).connect()


def test_sdk_whose_own_dependency_is_missing_names_that_module(monkeypatch: pytest.MonkeyPatch) -> None:
    error = ModuleNotFoundError("No module named 'pyrealdds'", name="pyrealdds")
    msg = _message(monkeypatch, "pyrealsense2", error)
    assert (
        "installed but" in msg
        and "'pyrealdds'" in msg
        and "pip install --force-reinstall pyrealsense2" in msg
    )
    assert "not installed;" not in msg


def test_an_sdk_loaded_through_ctypes_that_cannot_find_its_library(monkeypatch: pytest.MonkeyPatch) -> None:
    msg = _message(monkeypatch, "pyrealsense2", OSError(NO_LIBUSB))
    assert "cannot load libusb-1.0.so.0; install it with: apt-get install libusb-1.0-0" in msg


def test_an_sdk_that_is_not_installed_still_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    msg = _message(
        monkeypatch,
        "pyrealsense2",
        ModuleNotFoundError("No module named 'pyrealsense2'", name="pyrealsense2"),
    )
    assert "which is not installed; install it with: pip install 'dlotk[hardware]'" in msg


# --- OpenGL without a display ------------------------------------------------------------------

# Renders one frame through the twin's overhead camera, as `dlotk run --rig sim-twin` does.
RENDER_THROUGH_THE_TWIN = """
import os, sys
import dlotk
from dlotk.hw.sim_camera import SimCamera
from dlotk.hw.twin import TwinWorld
from dlotk.sim.config import EnvConfig

world = TwinWorld(EnvConfig(), 1 / 30)
with SimCamera(world.model, world.render_data) as camera:
    image = camera.read().image
print(os.environ.get("MUJOCO_GL"), dlotk.gl.chosen, image.shape, float(image.std()))
"""


def _headless_env(**extra: str) -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY", "PYOPENGL_PLATFORM")
    }
    return {**env, **extra}


def _python(code: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, timeout=300
    )


def _egl_loads() -> bool:
    try:
        ctypes.CDLL("libEGL.so.1")
    except OSError:
        return False
    return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="MUJOCO_GL's offscreen backends are Linux's")
def test_the_twin_renders_without_a_display_or_mujoco_gl() -> None:
    if not _egl_loads():
        pytest.skip("no libEGL here (.ci/system-deps installs it)")
    proc = _python(RENDER_THROUGH_THE_TWIN, _headless_env())
    assert proc.returncode == 0, proc.stderr
    backend, chosen, *rest = proc.stdout.split(maxsplit=2)
    assert backend == chosen == "egl", proc.stdout
    assert "(480, 640, 3)" in rest[0] and float(rest[0].rsplit(maxsplit=1)[-1]) > 1.0, proc.stdout
    assert "GLFW" not in proc.stderr, proc.stderr


def test_a_backend_or_display_the_user_chose_is_left_alone() -> None:
    code = "import os, dlotk; print(os.environ.get('MUJOCO_GL'), dlotk.gl.chosen)"
    assert _python(code, _headless_env(MUJOCO_GL="osmesa")).stdout.split() == ["osmesa", "None"]
    assert _python(code, _headless_env(DISPLAY=":0")).stdout.split() == ["None", "None"]
    # PYOPENGL_PLATFORM=osmesa rules EGL out (MuJoCo's EGL backend refuses it): osmesa or nothing.
    import dlotk.gl

    osmesa = "osmesa" if dlotk.gl._loadable("osmesa") else "None"
    assert _python(code, _headless_env(PYOPENGL_PLATFORM="osmesa")).stdout.split() == [osmesa, osmesa]
    assert _python(code, _headless_env(WAYLAND_DISPLAY="wayland-0")).stdout.split() == ["None", "None"]


def test_import_dlotk_stays_cheap() -> None:
    code = (
        "import sys, dlotk; "
        "print(sorted(m for m in ('numpy', 'mujoco', 'gymnasium', 'torch', 'dlotk.sim') if m in sys.modules))"
    )
    proc = _python(code, _headless_env())
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stdout + proc.stderr


def test_a_renderer_that_fails_names_the_backend_and_how_to_change_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import mujoco

    import dlotk.gl
    from dlotk.hw.sim_camera import SimCamera
    from dlotk.hw.twin import TwinWorld
    from dlotk.sim.config import EnvConfig

    def no_context(*args: object, **kwargs: object) -> None:
        raise RuntimeError("an OpenGL platform library has not been loaded into this process")

    world = TwinWorld(EnvConfig(), 1 / 30)
    monkeypatch.setattr(mujoco, "Renderer", no_context)
    cases = [
        ({"MUJOCO_GL": "egl"}, "egl", "with MUJOCO_GL=egl, which dlotk chose as there is no display"),
        ({"MUJOCO_GL": "osmesa"}, None, "with MUJOCO_GL=osmesa, as set in the environment"),
        ({"DISPLAY": ":0"}, None, "with MUJOCO_GL unset, so GLFW on the display"),
    ]
    for env, chosen, says in cases:
        for name in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY"):
            monkeypatch.delenv(name, raising=False)
        for name, value in env.items():
            monkeypatch.setenv(name, value)
        monkeypatch.setattr(dlotk.gl, "chosen", chosen)
        with pytest.raises(HardwareError) as info:
            SimCamera(world.model, world.render_data).connect()
        msg = str(info.value)
        assert "\n" not in msg and msg.startswith("sim camera: cannot open an offscreen renderer"), msg
        assert says in msg and "not been loaded" in msg and "MUJOCO_GL=" in msg.split(";")[-1], msg
    assert str(info.value).endswith(
        "set MUJOCO_GL=egl (apt-get install libegl1 libgl1-mesa-dri) or MUJOCO_GL=osmesa (apt-get install libosmesa6)"
    )


# --- what CI and the README install ------------------------------------------------------------

SYSTEM_DEPS = ROOT / ".ci" / "system-deps"


def _readme_test_block() -> str:
    readme = (ROOT / "README.md").read_text()
    at = readme.index("python -m pytest -q tests")
    return readme[readme.rindex("```bash", 0, at) : readme.index("```", at)]


def _pip_extras(text: str) -> str:
    line = next(ln for ln in text.splitlines() if "pip install" in ln and "-e " in ln)
    return line[line.index('".[') : line.index(']"') + 2]


def test_ci_and_the_readme_install_the_same_system_and_python_packages() -> None:
    ci = (ROOT / ".ci" / "run").read_text()
    block = _readme_test_block()
    assert ".ci/system-deps" in block, block
    assert ci.index("\n.ci/system-deps") < ci.index("pip install"), ci
    assert _pip_extras(ci) == _pip_extras(block) == '".[dev,hardware,ray,bench]"'
    script = SYSTEM_DEPS.read_text()
    packages = (
        script[script.index("PACKAGES=(") : script.index(")", script.index("PACKAGES=("))]
        .split("(")[1]
        .split()
    )
    readme = (ROOT / "README.md").read_text()
    for package in packages:
        assert package in readme, f"the README does not name the system package {package}"
    from dlotk.hw.base import SYSTEM_PACKAGES

    # What an SDK's message tells the user to apt-get install is what CI installs.
    assert set(SYSTEM_PACKAGES.values()) <= set(packages)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the system packages are Linux's")
def test_this_machine_has_the_system_packages() -> None:
    # .ci/run runs .ci/system-deps first; a fresh machine without libusb fails here (and in the
    # pyrealsense2 tests) until it has.
    proc = subprocess.run([str(SYSTEM_DEPS), "--check"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, f"{proc.stdout}{proc.stderr}; run .ci/system-deps as root"
