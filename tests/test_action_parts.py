"""policy.sample_parts (each part of an action sampled or at its mode) and experiments/action_parts.py,
which evaluates a run's policy with every subset of its action's random parts sampled."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hapticjax import policy as P


def mixture_dist(lead=(5,), m=4, d=3):
    rng = np.random.default_rng(0)
    return P.HybridDist(jnp.asarray(rng.normal(size=lead + (2,)), jnp.float32),
                        jnp.asarray(np.tanh(rng.normal(size=lead + (m, d))), jnp.float32),
                        jnp.asarray(rng.normal(size=lead + (d,)) * 0.3 - 1.0, jnp.float32),
                        jnp.asarray(rng.normal(size=lead + (m,)), jnp.float32))


@pytest.mark.parametrize("mixture", [True, False])
def test_all_parts_sampled_is_sample_and_none_is_mode(mixture):
    dist = mixture_dist()
    if not mixture:
        dist = P.HybridDist(dist.decision_logits, dist.mean[..., 0, :], dist.log_sigma)
    key = jax.random.PRNGKey(3)
    for got, want in ((P.sample_parts(key, dist, P.ACTION_PARTS), P.sample(key, dist)),
                      (P.sample_parts(key, dist, ()), P.mode(dist))):
        for a, b in zip(got, want):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # one part sampled: the others at their mode
    dec, glance = P.sample_parts(key, dist, ("noise",))
    mode_dec, mode_glance = P.mode(dist)
    np.testing.assert_array_equal(dec, mode_dec)
    assert not np.allclose(glance, mode_glance)
    dec, glance = P.sample_parts(key, dist, ("decision",))
    np.testing.assert_array_equal(glance, mode_glance)
    with pytest.raises(ValueError, match="unknown action parts"):
        P.sample_parts(key, dist, ("sigma",))


def test_action_parts_evaluates_every_subset_on_a_run(tiny_run, tmp_path):
    """The script on a trained run: 8 rows, the deterministic one first and the stochastic last, each
    with every seed, written as JSON and markdown; bad input exits 2."""
    from experiments import action_parts
    from experiments.script import run_main

    out = tmp_path / "res"
    assert action_parts.main(["--run", str(tiny_run), "--episodes", "2", "--results-dir", str(out)]) == 0
    res = json.loads((out / "action_parts.json").read_text())
    assert [r["sampled"] for r in res["rows"]][0] == [] and res["rows"][-1]["sampled"] == ["decision", "component", "noise"]
    assert len(res["rows"]) == 8 and len({tuple(r["sampled"]) for r in res["rows"]}) == 8
    for r in res["rows"]:
        assert len(r["per_seed"]["accuracy"]) == 2 and all(0 <= a <= 1 for a in r["per_seed"]["accuracy"])
        assert all(1 <= g <= 10 for g in r["per_seed"]["glances"])   # three glances forced (TINY_RUN)
    recorded = json.loads((tiny_run / "table.json").read_text())["digest"]
    assert res["episodes_per_object"] == 2 and res["table_digest"] == res["trained_on_digest"] == recorded
    assert "nothing (deterministic)" in (out / "action_parts.md").read_text()
    assert run_main("action_parts", action_parts.main, ["--run", str(tmp_path / "none")]) == 2
    assert run_main("action_parts", action_parts.main, ["--run", str(tiny_run), "--episodes", "0"]) == 2
