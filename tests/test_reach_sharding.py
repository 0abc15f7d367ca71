"""run_batch's sharded path: 4 forced host devices give the single-device result
(the subprocess leaves JAX's x64 flag off: the config's float64 precision holds)."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from jlearn import reach, runner

CFG = dict(method="lm", n_per_cluster=2, max_moves=20)  # sharding is method-independent
SIGMAS = (0.01, 0.05)
N_RUNS = 3  # not a multiple of 4: exercises the padding

SCRIPT = textwrap.dedent(f"""
    import json, sys
    import jax
    import numpy as np
    from jax.sharding import NamedSharding
    from jlearn import reach, runner
    assert jax.local_device_count() == 4, jax.local_devices()
    cfg = reach.ReachConfig(**{CFG!r})
    keys = jax.random.split(jax.random.PRNGKey(0), {N_RUNS})
    k, s, R = runner.place(keys, {SIGMAS!r})
    assert R == {N_RUNS} and k.shape[0] == 4
    assert isinstance(k.sharding, NamedSharding) and len(k.sharding.device_set) == 4
    assert s.sharding.is_fully_replicated
    r = reach.run_batch(cfg, keys, {SIGMAS!r}, chunk=17)
    assert r.error.dtype == np.float64
    json.dump({{"sharded": {{f: np.asarray(v).tolist() for f, v in r._asdict().items()}}}}, sys.stdout)
""")


@pytest.mark.slow  # a subprocess with 4 host devices compiles the sharded program
def test_sharded_equals_single_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))), timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    cfg = reach.ReachConfig(**CFG)
    assert jax.local_device_count() == 1
    k, _, R = runner.place(jax.random.split(jax.random.PRNGKey(0), N_RUNS), SIGMAS)
    assert k.shape[0] == N_RUNS == R  # one device: nothing padded or sharded
    single = reach.run_batch(cfg, jax.random.split(jax.random.PRNGKey(0), N_RUNS), SIGMAS)
    for name in ("sharded",):
        got = {f: np.asarray(v) for f, v in out[name].items()}
        assert got["moves"].shape == (len(SIGMAS), N_RUNS, cfg.n_targets)
        for f in ("moves", "reached", "n_updates", "n_rfs", "cluster", "n_overflow"):
            np.testing.assert_array_equal(got[f], getattr(single, f), err_msg=f"{name}.{f}")
        for f in ("error", "true_error", "targets"):
            np.testing.assert_allclose(got[f], getattr(single, f), rtol=0, atol=1e-6, err_msg=f"{name}.{f}")
