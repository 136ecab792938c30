"""The particle IBM on the device (engine/cuda/ibm_kernels.py, engine/cuda/rigid.py,
engine/cuda/ibm.py) against the CPU path (engine/ibm), kernel by kernel and one whole RK step of
``CudaParticleModel`` against ``ParticleModel``, on a pipe and on a walled box of 12 x 16 x 16
cells with two spheres (one across a periodic boundary, one near the wall), to 1e-12 relative to
the scale of each quantity (the atomics of spreading reorder sums).

Without a GPU (CI) everything runs under Numba's CUDA simulator, which tests/conftest.py switches
on unless PIPEBED_TEST_GPU=1 asks for the real device.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from numba import cuda

from pipebed.engine import ibm
from pipebed.engine.contacts.integration import free_motion as cpu_free_motion
from pipebed.engine.contacts.state import ContactSetup, ContactState
from pipebed.engine.cuda import ibm_kernels as kern
from pipebed.engine.cuda import rigid as drigid
from pipebed.engine.cuda.ibm import CudaParticleModel
from pipebed.engine.domain import Domain
from pipebed.engine.grid import Grid
from pipebed.engine.rigid import ContactParams, Particles
from pipebed.engine.walls import PipeWall

DX = 0.1
RADIUS = 0.2
TOL = 1e-12


@dataclass
class Case:
    grid: Grid
    masks: list[np.ndarray] | None
    domain: Domain
    centres: np.ndarray


def _case(kind: str) -> Case:
    """A pipe of diameter 1.5 in a 1.2 x 1.6 x 1.6 box (sphere 1 at 0.3 dx from the wall along a
    diagonal), or the box with walls at z = 0 and z = 1.6 (sphere 1 at 0.2 dx from z = 0);
    sphere 0 across the periodic boundary x = 0 (and y = 0 in the box). 12 cells along x: the
    contacts' neighbour search needs a periodic length of twice its reach."""
    grid = Grid((12, 16, 16), DX, () if kind == "pipe" else ("z-", "z+"))
    if kind == "pipe":
        domain = Domain("pipe", grid.lengths, (), 1.5)
        masks = ibm.pipe_solid_masks(PipeWall(grid, domain))
        gap_centre = 0.75 - RADIUS - 0.03  # distance of sphere 1 from the pipe axis
        centres = np.array([[0.05, 0.8, 0.75],
                            [0.4, 0.8 + 0.8 * gap_centre, 0.8 + 0.6 * gap_centre]])
        return Case(grid, masks, domain, centres)
    domain = Domain("box", grid.lengths, ("z-", "z+"))
    centres = np.array([[0.05, 0.04, 0.8], [0.45, 0.9, RADIUS + 0.02]])
    return Case(grid, None, domain, centres)


CASES = {kind: _case(kind) for kind in ("pipe", "box")}


def _fields(grid: Grid, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.normal(size=grid.padded) for _ in range(3)]


def _particles(case: Case, fixed: bool = False) -> Particles:
    return Particles.create(case.centres, radius=RADIUS, density=2500.0,
                            velocity=[[0.1, 0.0, -0.05], [0.02, 0.03, -0.04]],
                            angular_velocity=[[0.0, 1.0, 0.0], [0.5, 0.0, 0.2]],
                            fixed=[False, fixed])


def _model(case: Case, **kw: Any) -> ibm.ParticleModel:
    return ibm.ParticleModel(case.grid, _particles(case), rho_f=1000.0, nu=1e-3,
                             gravity=[0.0, 0.0, -9.81], solid_masks=case.masks, **kw)


def _scattered(case: Case, n: int, seed: int) -> np.ndarray:
    """Markers everywhere in the box, up to half a cell beyond its faces."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-0.5 * DX, np.array(case.grid.lengths) + 0.5 * DX, size=(n, 3))


def _pack(particles: Particles) -> np.ndarray:
    pack = np.zeros((len(particles), drigid.PACK_WIDTH))
    pack[:, drigid.PACK_POSITION:drigid.PACK_POSITION + 3] = particles.position
    pack[:, drigid.PACK_VELOCITY:drigid.PACK_VELOCITY + 3] = particles.velocity
    pack[:, drigid.PACK_OMEGA:drigid.PACK_OMEGA + 3] = particles.angular_velocity
    pack[:, drigid.PACK_FIXED] = particles.fixed
    return pack


def _close(got: Any, want: np.ndarray, scale: float | None = None) -> None:
    """|got - want| <= 1e-12 scale, scale max |want| unless given."""
    got = got.copy_to_host() if hasattr(got, "copy_to_host") else np.asarray(got)
    scale = float(np.abs(want).max()) if scale is None else scale
    assert scale > 0.0
    np.testing.assert_allclose(got, want, rtol=0.0, atol=TOL * scale)


# ---- kernel by kernel ------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["pipe", "box"])
def test_markers_and_interpolation(kind: str) -> None:
    """Marker positions from the rigid motion (15), (16) and the velocity interpolated to them
    with the 3-point kernel, at the spheres' markers and at markers scattered over the box (ghost
    layers and walls included)."""
    case = CASES[kind]
    model = _model(case)
    X = np.empty_like(model.offset)
    ibm.place_markers(case.centres, model.owner, model.offset, X)
    dX = cuda.device_array(X.shape)
    kern.place_markers[kern.launch(len(X))](cuda.to_device(_pack(model.particles)),
                                            cuda.to_device(model.owner),
                                            cuda.to_device(model.offset), dX)
    _close(dX, X)
    fields = _fields(case.grid, 1)
    dev = [cuda.to_device(f) for f in fields]
    for markers in (X, _scattered(case, 200, 2)):
        want = np.empty_like(markers)
        ibm.interpolate(*fields, markers, DX, model.origin, model.periodic, want)
        got = cuda.device_array(markers.shape)
        kern.interpolate[kern.launch(3 * len(markers))](*dev, cuda.to_device(markers), DX,
                                                        cuda.to_device(model.origin),
                                                        cuda.to_device(model.periodic), got)
        _close(got, want)


@pytest.mark.parametrize("relax", [1.0, 0.4])
def test_marker_forces(relax: float) -> None:
    """The marker force (13), (14) over two forcing iterations, the second sphere fixed (its
    markers forced to rest), with and without the slip relaxation."""
    case = CASES["pipe"]
    model = _model(case)
    particles = _particles(case, fixed=True)
    rng = np.random.default_rng(3)
    m = model.offset.shape[0]
    U, U_from = rng.normal(size=(2, m, 3))
    velocity = np.where(particles.fixed[:, None], 0.0, particles.velocity)
    omega = np.where(particles.fixed[:, None], 0.0, particles.angular_velocity)
    F, total = np.empty((m, 3)), np.zeros((m, 3))
    dF, dtotal = cuda.device_array((m, 3)), cuda.device_array((m, 3))
    args = [cuda.to_device(a) for a in (U, U_from)]
    pack = cuda.to_device(_pack(particles))
    for it in range(2):
        ibm.marker_forces(U, U_from, relax, model.offset, model.owner, velocity, omega, 250.0, F,
                          total)
        kern.marker_forces[kern.launch(m)](*args, relax, cuda.to_device(model.offset),
                                           cuda.to_device(model.owner), pack, 250.0, dF, dtotal,
                                           int(it == 0))
        _close(dF, F)
        _close(dtotal, total)
        U = U + 0.1
        args[0] = cuda.to_device(U)


@pytest.mark.parametrize("kind", ["pipe", "box"])
def test_spread_with_atomics_and_ghost_images(kind: str) -> None:
    """Spreading (8) of scattered marker forces, with overlapping stencils across periodic
    boundaries and walls, onto a field, then the ghost images: the whole padded field matches the
    CPU's coloured spreading and ``refresh_ghosts`` to 1e-12 of its scale."""
    case = CASES[kind]
    model = _model(case)
    rng = np.random.default_rng(4)
    X = _scattered(case, 300, 5)
    F = rng.normal(size=X.shape)
    dV = np.full(len(X), DX**3)
    fields = _fields(case.grid, 6)
    dev = [cuda.to_device(f) for f in fields]
    axis, n_slabs = ibm.slab_layout(case.grid.shape, case.grid.periodic)
    order, start = np.empty(len(X), dtype=np.int64), np.empty(n_slabs + 1, dtype=np.int64)
    ibm.sort_into_slabs(X, axis, DX, case.grid.shape[axis], int(model.periodic[axis]), n_slabs,
                        order, start)
    ibm.spread(*fields, X, F, dV, 0.7, DX, model.origin, model.periodic, order, start)
    for c, f in enumerate(fields):
        ibm.refresh_ghosts(f, X, DX, model.origin[c], model.periodic)
    dX, origin, periodic = (cuda.to_device(a) for a in (X, model.origin, model.periodic))
    kern.spread[kern.launch(3 * len(X))](*dev, dX, cuda.to_device(F), cuda.to_device(dV), 0.7,
                                         DX, origin, periodic)
    kern.refresh_ghosts[kern.launch(3 * len(X))](*dev, dX, DX, origin, periodic)
    for got, want in zip(dev, fields, strict=True):
        _close(got, want)


@pytest.mark.parametrize("kind", ["pipe", "box"])
def test_kept_shares_and_reaction(kind: str) -> None:
    """The kept shares of the marker forces (the pipe-wall masks or the box walls) and the
    reaction on each sphere (30), (31), for the spheres' markers and for scattered ones."""
    case = CASES[kind]
    model = _model(case)
    X = np.empty_like(model.offset)
    ibm.place_markers(case.centres, model.owner, model.offset, X)
    for markers in (X, _scattered(case, 200, 7)):
        m = len(markers)
        kept, moment = np.empty((m, 3)), np.empty((m, 3, 3))
        ibm.kept_shares(markers, DX, model._shape, model.origin, model.periodic, model._solid,
                        model._near, model._use_solid, kept, moment)
        dkept, dmoment = cuda.device_array((m, 3)), cuda.device_array((m, 3, 3))
        kern.kept_shares[kern.launch(m)](cuda.to_device(markers), DX,
                                         cuda.to_device(model._shape),
                                         cuda.to_device(model.origin),
                                         cuda.to_device(model.periodic),
                                         cuda.to_device(model._solid.astype(np.uint8)),
                                         cuda.to_device(model._near.astype(np.uint8)),
                                         model._use_solid, dkept, dmoment)
        _close(dkept, kept, 1.0)
        _close(dmoment, moment, DX)
        if markers is X:  # sphere 1's markers, next to the wall, lose kernel weight there
            near_wall = kept[model.first[1]:].min()
            assert near_wall < 0.8 and kept[:model.first[1]].min() > 1.0 - 1e-12
    assert kept.min() < 0.5  # and so do the scattered markers
    rng = np.random.default_rng(8)
    F = rng.normal(size=X.shape)
    ibm.kept_shares(X, DX, model._shape, model.origin, model.periodic, model._solid,
                    model._near, model._use_solid, kept[:len(X)], moment[:len(X)])
    force, torque = np.empty((2, 3)), np.empty((2, 3))
    ibm.marker_moments(F, model.dV, model.offset, model.first, kept[:len(X)], moment[:len(X)],
                       force, torque)
    dforce, dtorque = cuda.device_array((2, 3)), cuda.device_array((2, 3))
    kern.marker_moments[kern.launch(2)](*(cuda.to_device(a) for a in (
        F, model.dV, model.offset, model.first, kept[:len(X)], moment[:len(X)])), dforce, dtorque)
    scale = float(np.abs(F).max() * model.dV.sum())
    _close(dforce, force, scale)
    _close(dtorque, torque, scale * RADIUS)


@pytest.mark.parametrize("kind", ["pipe", "box"])
def test_internal_integrals(kind: str) -> None:
    """The fluid momentum and angular momentum inside each sphere (32), (33) with the volume
    fractions of the cut cells, across the periodic boundary and next to the wall."""
    case = CASES[kind]
    model = _model(case)
    fields = _fields(case.grid, 9)
    momentum, angular = np.empty((2, 3)), np.empty((2, 3))
    ibm.internal_integrals(*fields, case.centres, model.radius, DX, model.origin,
                           model.periodic, momentum, angular)
    n_planes = kern.plane_count(RADIUS, DX)
    partial = cuda.device_array((2, 3, n_planes, 4))
    kern.integrals_planes[kern.launch(2 * 3 * n_planes)](
        *(cuda.to_device(f) for f in fields), cuda.to_device(_pack(model.particles)),
        cuda.to_device(model.radius), DX, cuda.to_device(model.origin),
        cuda.to_device(model.periodic), partial)
    dmom, dang = cuda.device_array((2, 3)), cuda.device_array((2, 3))
    kern.integrals_reduce[kern.launch(2)](partial, DX, dmom, dang)
    scale = float(model.volume[0])  # |u| ~ 1: the momentum of a sphere of fluid
    _close(dmom, momentum, scale)
    _close(dang, angular, scale * RADIUS)
    assert np.abs(momentum).max() > 0.05 * scale  # random fields: the sums are not trivial


def test_coupling_and_free_motion() -> None:
    """The stage's fluid force on the spheres (3), (4) and their closed-form motion (34), (35)
    without contacts, the position wrapped across the periodic boundaries (sphere 0 leaves through
    x = 0 and y = L_y), the fixed sphere held."""
    case = CASES["box"]
    particles = _particles(case, fixed=True)
    particles.position[0] = [0.002, 1.599, 0.8]
    particles.velocity[0] = [-3.0, 2.0, 0.0]
    model = ibm.ParticleModel(case.grid, particles, rho_f=1000.0, nu=1e-3,
                              gravity=[0.0, 0.0, -9.81])
    rng = np.random.default_rng(10)
    mom, ang, mom_prev, ang_prev, fib, tib = rng.normal(size=(6, 2, 3)) * 1e-3
    zdt = 0.002
    force = 1000.0 * ((mom - mom_prev) / zdt - fib)
    torque = 1000.0 * ((ang - ang_prev) / zdt - tib)
    weight = (model.mass - 1000.0 * model.volume)[:, None] * model.gravity[None, :]
    dv = zdt * (force + weight) / model.mass[:, None]
    dw = zdt * torque / model.inertia[:, None]
    dv[particles.fixed] = 0.0
    dw[particles.fixed] = 0.0
    pack = cuda.to_device(_pack(particles))
    dprev = [cuda.to_device(a) for a in (mom_prev, ang_prev)]
    drigid.coupling[kern.launch(2)](pack, cuda.to_device(mom), cuda.to_device(ang), *dprev,
                                    cuda.to_device(fib), cuda.to_device(tib), 1000.0, zdt,
                                    *(cuda.to_device(a) for a in (model.mass, model.volume,
                                                                  model.inertia, model.gravity)))
    cpu_free_motion(particles, dv, dw, zdt, model.lengths, model.periodic.astype(bool))
    drigid.free_motion[kern.launch(2)](pack, zdt, cuda.to_device(model.lengths),
                                       cuda.to_device(model.periodic))
    got = pack.copy_to_host()
    P = drigid
    _close(got[:, P.PACK_FORCE:P.PACK_FORCE + 3], force)
    _close(got[:, P.PACK_TORQUE:P.PACK_TORQUE + 3], torque)
    _close(got[:, P.PACK_DV:P.PACK_DV + 3], dv)
    _close(got[:, P.PACK_DW:P.PACK_DW + 3], dw)
    _close(got[:, P.PACK_POSITION:P.PACK_POSITION + 3], particles.position, 1.0)
    _close(got[:, P.PACK_VELOCITY:P.PACK_VELOCITY + 3], particles.velocity)
    _close(got[:, P.PACK_OMEGA:P.PACK_OMEGA + 3], particles.angular_velocity)
    _close(dprev[0], mom)
    assert 1.1 < particles.position[0, 0] < 1.2 and particles.position[0, 1] < 0.01


# ---- the whole model ---------------------------------------------------------------------
def _contacts(case: Case) -> ContactSetup:
    params = ContactParams(fluid_dt=0.003, viscosity=1e-3, grid_spacing=DX)
    return ContactSetup(ContactState(), case.domain.particle_geometry(), params, 4)


def _pair(case: Case, contacts: bool) -> tuple[ibm.ParticleModel, CudaParticleModel]:
    kw: dict[str, Any] = dict(rho_f=1000.0, nu=1e-3, gravity=[0.0, 0.0, -9.81],
                              solid_masks=case.masks, forcing_iterations=2, slip_time=0.001)
    cpu = ibm.ParticleModel(case.grid, _particles(case), contacts=_contacts(case) if contacts
                            else None, **kw)
    dev = CudaParticleModel(case.grid, _particles(case), contacts=_contacts(case) if contacts
                            else None, **kw)
    return cpu, dev


def _same_state(cpu: ibm.ParticleModel, dev: CudaParticleModel, fields: list[np.ndarray],
                dfields: list[Any]) -> None:
    for got, want in zip(dfields, fields, strict=True):
        _close(got, want)
    p, q = cpu.particles, dev.particles
    _close(q.position, p.position, 1.0)
    _close(q.velocity, p.velocity)
    _close(q.angular_velocity, p.angular_velocity)
    _close(dev.hydrodynamic_force, cpu.hydrodynamic_force)
    _close(dev.hydrodynamic_torque, cpu.hydrodynamic_torque)
    _close(dev.marker_force, cpu.marker_force)
    saved, want = dev.state_arrays(), cpu.state_arrays()
    assert saved.keys() == want.keys()
    for key, value in want.items():
        assert isinstance(saved[key], np.ndarray)
        _close(saved[key], value, max(float(np.abs(value).max()), 1e-30))


ZETA_DT = (0.0008, 0.0004, 0.0006)


def _stages(model: Any, fields: list[Any], stages: range) -> None:
    for k in stages:
        model.begin_stage(*fields)
        model.stage(*fields, k, ZETA_DT[k])


@pytest.mark.parametrize(("kind", "contacts", "arrays"),
                         [("pipe", False, "device"), ("pipe", True, "numpy"),
                          ("box", True, "device")])
def test_step_matches_cpu(kind: str, contacts: bool, arrays: str) -> None:
    """Three RK stages of ``CudaParticleModel`` (slip relaxation, two forcing iterations, a
    sphere 0.3 dx from the pipe wall or 0.2 dx from the box wall, with and without contacts and
    lubrication on the host) against ``ParticleModel`` from the same state: fields with their
    ghosts, particle motion, the fluid's force, the marker forces and the checkpoint state to
    1e-12. The fields are numba device arrays or (under the simulator, as the fluid step keeps
    them there) NumPy arrays."""
    case = CASES[kind]
    cpu, dev = _pair(case, contacts)
    fields = [0.05 * f for f in _fields(case.grid, 11)]
    dfields = [cuda.to_device(f) if arrays == "device" else f.copy() for f in fields]
    _stages(cpu, fields, range(3))
    _stages(dev, dfields, range(3))
    _same_state(cpu, dev, fields, dfields)
    assert np.abs(cpu.particles.position - case.centres).max() > 1e-5  # they moved
    if contacts:  # lubrication with the near wall acted on sphere 1
        assert np.abs(cpu.contacts.state.force[1]).max() > 0.0


def test_checkpoint_resumes_on_either_device() -> None:
    """A checkpoint of the device model continues on the CPU model, and one of the CPU model on
    the device, as if no checkpoint had been taken (NumPy state under the CPU's keys)."""
    case = CASES["pipe"]
    cpu, dev = _pair(case, contacts=False)
    fields = [0.05 * f for f in _fields(case.grid, 12)]
    first = [f.copy() for f in fields]
    _stages(dev, first, range(1))
    saved_dev = dev.state_arrays()
    _stages(cpu, fields, range(1))
    saved_cpu = cpu.state_arrays()
    cpu_from_dev, dev_from_cpu = _pair(case, contacts=False)
    cpu_from_dev.load_state(saved_dev)
    dev_from_cpu.load_state(saved_cpu)
    second = [f.copy() for f in first]
    _stages(cpu_from_dev, first, range(1, 2))
    _stages(dev_from_cpu, second, range(1, 2))
    _stages(cpu, fields, range(1, 2))
    for a, b, want in zip(first, second, fields, strict=True):
        _close(a, want)
        _close(b, want)
    for model in (cpu_from_dev, dev_from_cpu):
        _close(model.particles.position, cpu.particles.position, 1.0)
        _close(model.particles.velocity, cpu.particles.velocity)
