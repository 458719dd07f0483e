"""The compiled baseline: one member's closed loop in C++17 with fixed-size
Eigen types (``benchmarks/cpp/dvs_loop.cpp``), built with the system compiler.

This is the loop a researcher who wants speed and not gradients writes; ``jdvs
bench`` times it beside jdvs in the same process, on 1 and 2 threads, and
checks it against jdvs's trajectory (:func:`check`). It is the loop of
:mod:`jdvs.reference` (same timing of images, latency and finite-difference
image velocity; the law of Eq. 24 without DFC or manipulability term; semi-
implicit Euler), with L_J' qd in closed form instead of a central difference.

The source lives in the repository (``benchmarks/cpp``), looked up from the
working directory as the docs and notebooks tools do; Eigen's headers come
from the ``cmeel-eigen`` package (``pip install -e '.[bench]'``) or the
system (``/usr/include/eigen3``). Binaries are cached under
``$XDG_CACHE_HOME/jdvs/cpp`` (default ``~/.cache``), keyed on the source,
the flags and the sizes. :func:`build` raises :class:`Unavailable` where no
compiler, source or Eigen is found: the benchmark then reports the C++ rows
as skipped.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from typing import Optional

import numpy as np

from jdvs.errors import InputError

SOURCE = os.path.join("benchmarks", "cpp", "dvs_loop.cpp")
FLAGS = ("-std=c++17", "-O3", "-march=native", "-DNDEBUG", "-pthread")


class Unavailable(RuntimeError):
    """No compiler, no source or no Eigen headers on this machine."""


def source_path(root: str = ".") -> str:
    path = os.path.abspath(os.path.join(root, SOURCE))
    if not os.path.isfile(path):
        raise Unavailable(f"{SOURCE} not found under {os.path.abspath(root)} (run from the repository)")
    return path


def compiler() -> str:
    for name in (os.environ.get("CXX"), "g++", "clang++", "c++"):
        if name and shutil.which(name):
            return shutil.which(name)
    raise Unavailable("no C++ compiler (set CXX, or install g++ or clang++)")


def eigen_include() -> str:
    """The folder that holds ``Eigen/Dense``: cmeel-eigen's, else the system's."""
    roots = [os.path.join(p, "cmeel.prefix", "include", "eigen3") for p in sys.path if p]
    for root in roots + ["/usr/include/eigen3", "/usr/local/include/eigen3"]:
        if os.path.isfile(os.path.join(root, "Eigen", "Dense")):
            return root
    raise Unavailable("Eigen headers not found: pip install cmeel-eigen (the bench extra)")


def _cache_dir() -> str:
    from jdvs.cpu import user_cache_dir

    return user_cache_dir("cpp")


def build(n: int, points: int, root: str = ".") -> dict:
    """Compile the loop for ``n`` joints and ``points`` image points (cached):
    {"binary", "command", "compiler", "version", "flags", "compile_s"} (compile_s 0 on a hit)."""
    import time

    src, cxx, inc = source_path(root), compiler(), eigen_include()
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    flags = list(FLAGS) + [f"-DJDVS_N={n}", f"-DJDVS_P={points}"]
    with open(src, "rb") as fh:
        key = hashlib.sha256(fh.read() + "\0".join([version, inc] + flags).encode()).hexdigest()[:16]
    binary = os.path.join(_cache_dir(), f"dvs_loop-{key}")
    command = [cxx, *flags, "-I", inc, src, "-o", binary]
    t0 = time.perf_counter()
    if not os.path.isfile(binary):
        os.makedirs(_cache_dir(), exist_ok=True)
        tmp = f"{binary}.{os.getpid()}.tmp"
        done = subprocess.run(command[:-1] + [tmp], capture_output=True, text=True)
        if done.returncode != 0:
            raise Unavailable(f"compiling {src} failed:\n{done.stderr[-2000:]}")
        os.replace(tmp, binary)  # atomic: a concurrent build never runs a half-written file
    return dict(binary=binary, command=" ".join(command), compiler=cxx, version=version,
                flags=flags, compile_s=time.perf_counter() - t0)


def write_input(path: str, robot, camera, params, scenario, settings, *, tau_max,
                depth_scale: float) -> None:
    """The numbers of one member in dvs_loop.cpp's order (its main())."""
    if any(t != "revolute" for t in robot.joint_types):
        raise InputError("C++ reference loop: revolute joints only")
    if settings.integrator != "semi_implicit_euler" or settings.control != "sampled" \
            or settings.control_every != 1 or settings.image_velocity != "finite_difference":
        raise InputError("C++ reference loop: semi_implicit_euler, control 'sampled' every step, "
                         "finite-difference image velocity only")
    f = lambda x: np.asarray(x, dtype=np.float64)
    path_ = scenario.path
    targets = f(scenario.targets).reshape(-1, 3)
    k = 2 * targets.shape[0]

    def per_coord(x):  # a gain per image coordinate: per (u, v) pair, repeated over the points
        x = f(x).reshape(-1)
        if k % x.size:
            raise InputError(f"C++ reference loop: {x.size} gains for {k} image coordinates")
        return np.resize(x, k)

    parts = [[robot.n, targets.shape[0], f(path_.cos_coef).shape[0]],
             f(robot.origin), f(robot.axis), f(robot.mass), f(robot.com), f(robot.inertia),
             f(robot.armature), f(robot.gravity), f(robot.tool),
             [camera.fu, camera.fv, camera.u0, camera.v0], [params.a], f(params.D),
             per_coord(params.K_P), per_coord(params.K_D), [params.k_Dr, depth_scale], f(tau_max),
             targets, f(path_.centre), f(path_.cos_coef), f(path_.sin_coef),
             [path_.omega, path_.phase], f(scenario.q0), f(scenario.qd0),
             [settings.dt, settings.steps, settings.camera_every, settings.camera_latency]]
    with open(path, "w", encoding="utf-8") as fh:
        for part in parts:
            fh.write(" ".join(repr(float(x)) for x in np.asarray(part, dtype=np.float64).reshape(-1)))
            fh.write("\n")


def run(binary: str, input_path: str, *, members: int, threads: int, repeats: int = 3,
        trace: Optional[str] = None, timeout: float = 600.0) -> dict:
    """One timing of ``members`` copies of the member over ``threads`` threads
    (best of ``repeats``): dvs_loop's JSON line as a dict."""
    cmd = [binary, input_path, "--members", str(members), "--threads", str(threads),
           "--repeats", str(repeats)] + (["--trace", trace] if trace else [])
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {done.stderr[-2000:]}")
    return json.loads(done.stdout)


def trajectory(binary: str, input_path: str, n: int) -> np.ndarray:
    """Member 0's q after every step, (steps + 1, n)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "q.bin")
        run(binary, input_path, members=1, threads=1, repeats=1, trace=out)
        return np.fromfile(out, dtype=np.float64).reshape(-1, n)
