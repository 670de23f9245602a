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
