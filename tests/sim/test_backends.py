"""sim.backends: a new workload written against the Sim interface alone (no backend module touched).

The workload: a free 10 cm box dropped on a plane next to a kinematic (mocap) pusher, in a batch of two worlds, stepped
through ``sim.backends.make`` on native MuJoCo, MJX-JAX and MuJoCo Warp (warp-lang runs on a CPU). Checks:
free fall against the analytic semi-implicit Euler solution, an inactive world frozen exactly, the three
implementations on the same trajectory (box landing, then pushed by the mocap body moved through ``set_state``)
within 2 mm / 2 degrees, and one-paragraph errors from ``resolve`` / ``make``.
"""

import mujoco
import numpy as np
import pytest

from sim import backends

FAST_XLA = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
DT, G, HALF, Z0 = 0.004, 9.81, 0.05, 0.2  # timestep s, gravity m/s^2, box half size m, release height m
XML = f"""<mujoco>
  <option timestep="{DT}" iterations="20" ls_iterations="10"/>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1"/>
    <body name="box" pos="0 0 {Z0}"><freejoint/><geom type="box" size="{HALF} {HALF} {HALF}" mass="0.5"/></body>
    <body name="pusher" mocap="true" pos="-0.12 0 0.05"><geom type="box" size="0.02 0.1 0.04"/></body>
  </worldbody>
</mujoco>"""
IMPLS = ["native", "jax"] + (["warp"] if backends.warp_available() else [])


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_string(XML)


def _options():
    return backends.Options(mjx=backends.MjxOptions(compiler_options=FAST_XLA),
                            warp=backends.WarpOptions(compiler_options=FAST_XLA), native=backends.NativeOptions(nthread=2))


def _workload(model, impl):
    """Box trajectory of the workload on ``impl``: qpos (chunk, world, 7) after each chunk of 25 steps."""
    sim = backends.make(model, 2, impl, _options())
    assert isinstance(sim, backends.Sim) and sim.batch == 2
    qpos0 = np.tile(model.qpos0, (2, 1))
    qpos0[1, 1] = 0.04  # world 1: box elsewhere (still in the pusher's way), idle for the first chunk
    mocap = np.tile(model.body_pos[model.body("pusher").id], (2, 1, 1))
    sim.set_state(np.arange(2), qpos0, np.zeros((2, model.nv)), mocap)
    out = []
    try:
        sim.advance(25, np.array([True, False]))
        out.append(sim.get()[0])
        for k in range(5):  # fall, land, rest
            sim.advance(25, np.ones(2, bool))
            out.append(sim.get()[0])
        qpos, qvel = sim.get()
        for k in range(6):  # the pusher moves +1.5 cm per chunk in x and pushes the box (an RL env's action)
            mocap[:, 0, 0] += 0.015
            sim.set_state(np.arange(2), qpos, qvel, mocap)
            sim.advance(25, np.ones(2, bool))
            qpos, qvel = sim.get()
            out.append(qpos)
        assert sim.raw_steps >= 11 * 25 * (1 if impl == "native" else 2)
        st = sim.stats()
        assert st["raw_steps"] == sim.raw_steps and st["compile_s"] >= 0
    finally:
        sim.close()
    return np.stack(out), qpos0


@pytest.fixture(scope="module")
def runs(model):
    return {impl: _workload(model, impl) for impl in IMPLS}


@pytest.mark.slow
@pytest.mark.parametrize("impl", IMPLS)
def test_free_fall_and_frozen_world(runs, impl):
    """25 steps of free fall (5 cm down, the box still 10 cm above the floor) match semi-implicit Euler, z_n = z0 - g dt^2 n(n+1)/2;
    the world that was not active kept its state exactly."""
    traj, qpos0 = runs[impl]
    n = 25
    np.testing.assert_allclose(traj[0, 0, 2], Z0 - G * DT**2 * n * (n + 1) / 2, atol=1e-5)
    np.testing.assert_allclose(traj[0, 0, [0, 1]], 0.0, atol=1e-6)
    np.testing.assert_array_equal(traj[0, 1], qpos0[1].astype(np.float32) if impl != "native" else qpos0[1])


@pytest.mark.slow
@pytest.mark.parametrize("impl", [i for i in IMPLS if i != "native"])
def test_same_trajectory_as_native(runs, impl):
    """Landing, resting on a face and being pushed by the mocap body: the MJX implementations (float32) follow native
    MuJoCo's trajectory within 2 mm and 2 degrees at every chunk end, in both worlds."""
    nat, _ = runs["native"]
    got, _ = runs[impl]
    np.testing.assert_allclose(got[..., :3], nat[..., :3], atol=2e-3)
    dots = np.abs(np.sum(got[..., 3:] * nat[..., 3:], -1)) / np.linalg.norm(got[..., 3:], axis=-1)
    assert np.all(2 * np.arccos(np.clip(dots, 0, 1)) < np.deg2rad(2.0))


def test_workload_physics(runs):
    """The box comes to rest on the floor (centre at its half size) and the pusher moves it by several cm in +x."""
    nat, _ = runs["native"]
    np.testing.assert_allclose(nat[5, :, 2], HALF, atol=1e-3)
    assert np.all(nat[-1, :, 0] - nat[5, :, 0] > 0.02)


def test_resolve_and_make_errors(model):
    """Bad names give one-paragraph messages that list the valid values and name the fix."""
    for call, pattern in [
        (lambda: backends.resolve("bullet"), r"backend='bullet' is not a simulation backend\. Valid: auto .*Fix"),
        (lambda: backends.resolve("mjx", "cuda"), r"MJX implementation 'cuda' unknown\. Valid: auto .*Fix"),
        (lambda: backends.make(model, 1, "mjx"), r"implementation 'mjx' unknown; valid: native, jax, warp"),
        (lambda: backends.make(model, 0, "native"), r"batch must be >= 1"),
    ]:
        with pytest.raises(ValueError, match=pattern) as e:
            call()
        assert "\n" not in str(e.value)
    with pytest.raises(TypeError, match="native takes NativeOptions"):
        backends.make(model, 1, "native", backends.MjxOptions())
    with pytest.raises(ValueError, match="mjx_collision='warp' unknown for MJX-JAX"):
        backends.MjxOptions(collision="warp")
    r = backends.resolve("mujoco")
    assert r.impl is backends.Impl.NATIVE and r.backend == "mujoco"
    assert backends.resolve("mjx", "jax").backend == "mjx"
    # a workload with no MJX model: auto is native wherever it runs
    assert backends.resolve("auto", mjx_ready=False).impl is backends.Impl.NATIVE
