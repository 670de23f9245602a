"""Shared test helpers (importable: tests/ is on pytest's pythonpath)."""
import numpy as np


def unit(az_deg):
    """Unit vector(s) of azimuth(s) in deg in the tile frame: (sin a, -cos a)."""
    a = np.deg2rad(np.asarray(az_deg, dtype=float))
    return np.stack([np.sin(a), -np.cos(a)], axis=-1)


def consistent_slices(cam, psi, n, dist):
    """Scene points exactly on the slice rays: p_k = cam + d_k * u(psi + 360 k/n)."""
    u = unit(psi + 360.0 * np.arange(n) / n)
    return np.asarray(cam, float) + np.asarray(dist, float)[:, None] * u




def run_cli(capsys, *args):
    """Run the slicecli entry point in-process; returns (exit code, stdout, stderr)."""
    from slicecli.cli import main

    code = 0
    try:
        main([str(a) for a in args])
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    out = capsys.readouterr()
    return code, out.out, out.err


def write_poses(path, rows, header="query_id,slice,x,y,heading"):
    path.write_text(header + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")
    return path


def tagged_call(call, barrier, state, chunk):
    """``(pid, call(state, chunk))``: which worker ran a chunk. With ``barrier`` (a folder), a
    worker's first chunk waits (up to 10 s) until two workers have each started one, so a pool of
    two provably shares the work however fast the first worker is."""
    import os
    import time
    from pathlib import Path

    mark = Path(barrier, str(os.getpid())) if barrier else None
    if mark is not None and not mark.exists():
        mark.touch()
        t0 = time.time()
        while len(list(mark.parent.iterdir())) < 2 and time.time() - t0 < 10:
            time.sleep(0.01)
    return os.getpid(), call(state, chunk)


def held_on_node(call, node_id, marks, state, chunk):
    """``(Ray node id, call(state, chunk))``. On Ray node ``node_id`` the first chunk runs as
    usual (it creates ``marks/first``); every later one creates ``marks/held-<pid>-<n>`` and waits
    (up to 60 s, then runs as usual) for its node to be removed, which ends its process: a test
    removes the node at a known point, after one of its chunks came back and while another one
    is running there."""
    import os
    import time
    from pathlib import Path

    import ray

    here = ray.get_runtime_context().get_node_id()
    if here == node_id:
        try:
            os.close(os.open(Path(marks, "first"), os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            Path(marks, f"held-{os.getpid()}-{time.monotonic_ns()}").touch()
            t0 = time.time()
            while time.time() - t0 < 60:
                time.sleep(0.05)
    return here, call(state, chunk)


def record_workers(monkeypatch, barrier=None, by_value=False):
    """Route every :func:`slicecli.execution.map_chunks` call's chunks through
    :func:`tagged_call`; returns the list of (chunk index, worker pid) it fills as chunks come back.
    ``by_value``: Ray's pickle sends this module's functions by value (its workers cannot import
    ``_helpers``; the registration stays for the session, harmlessly)."""
    import functools
    import sys

    import slicecli.execution as execution

    if by_value:
        import ray.cloudpickle

        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    if barrier is not None:
        barrier.mkdir(parents=True, exist_ok=True)
        barrier = str(barrier)
    real, seen = execution.map_chunks, []

    def wrapped(ex, init, init_args, call, chunks, stats=None):
        it = real(ex, init, init_args, functools.partial(tagged_call, call, barrier), chunks, stats)

        def unwrap():
            for i, (pid, result) in it:
                seen.append((i, pid))
                yield i, result
        return unwrap()

    monkeypatch.setattr(execution, "map_chunks", wrapped)
    return seen


def assert_latlon_is_the_error(loc, truth, mpp_rel=0.0):
    """Every row's estimated ``lat, lon`` lies ``loc_err_m`` from the camera's true lat/lon.

    ``loc``: a LOC-like table (query_id, lat, lon, loc_err_m); ``truth``: {query_id: (lat, lon)}
    as the panorama names give them (6 decimals). ``loc_err_m`` is a pixel distance times the
    tile's m/px, the lat/lon come from the tile's geography, so they agree to: the names'
    rounding (half a unit of 1e-6 deg on each axis, <= 0.071 m at any latitude), plus a relative
    ``mpp_rel`` (the tile's m/px against the metres the world was laid out in; DReSS-D: UTM's)
    plus 1e-4 (the local projection against the sphere over a few hundred metres)."""
    import math

    from slicecli.geo import EARTH_RADIUS_M, haversine_m

    assert len(loc), "no rows to check"
    lat_t = np.array([truth[q][0] for q in loc["query_id"]])
    lon_t = np.array([truth[q][1] for q in loc["query_id"]])
    d = haversine_m(loc["lat"].to_numpy(float), loc["lon"].to_numpy(float), lat_t, lon_t)
    err = loc["loc_err_m"].to_numpy(float)
    rounding = math.hypot(1.0, 1.0) * 0.5e-6 * math.pi / 180 * EARTH_RADIUS_M
    tol = rounding + err * (mpp_rel + 1e-4)
    bad = np.flatnonzero(~(np.abs(d - err) <= tol))
    assert not len(bad), [(loc["query_id"].iloc[i], float(d[i]), float(err[i]), float(tol[i])) for i in bad[:5]]
