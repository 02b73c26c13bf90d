"""The numpy reference the compiled kernels are pinned to (test_fast.py, test_ckernel.py)."""

import numpy as np

from flockctl.model import Flock


def numpy_samples(pos, vel, p, steps, every, groups=None):
    """``Flock`` stepped ``steps`` times: positions and velocities every ``every`` steps, the
    start included, as the compiled kernels' ``run_flock`` returns them."""
    f = Flock(pos, vel, p, groups=groups)
    P, V = [f.pos.copy()], [f.vel.copy()]
    for k in range(steps):
        f.step()
        if (k + 1) % every == 0:
            P.append(f.pos.copy())
            V.append(f.vel.copy())
    return np.array(P), np.array(V)
