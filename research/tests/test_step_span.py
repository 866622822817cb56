"""Tests of hdca_research.step_span's measurement: the share of a step in the span of the steps
before it, on steps whose geometry is known."""

import json
import pathlib
import tempfile
import unittest

import numpy as np
from hdca_research import step_span


class Shares(unittest.TestCase):
    def test_steps_in_one_plane_are_wholly_in_its_span_and_an_orthogonal_one_not_at_all(self):
        e = np.eye(6)
        steps = [e[0], e[1], e[0] + 2 * e[1], 3 * e[1] - e[0]]
        self.assertEqual([round(s, 12) for s in step_span.shares(steps, 2)], [1.0, 1.0])
        self.assertAlmostEqual(step_span.shares([e[0], e[1], e[2]], 2)[0], 0.0)
        # Half in the span: (e0 + e3) / |.|: its e0 part carries half the squared norm.
        self.assertAlmostEqual(step_span.shares([e[0], e[0] + e[3]], 1)[0], 0.5)

    def test_random_directions_put_about_k_over_d_in_the_span(self):
        rng = np.random.default_rng(3)
        steps = list(rng.standard_normal((400, 100)))
        self.assertAlmostEqual(float(np.mean(step_span.shares(steps, 10))), 0.1, delta=0.01)

    def test_measure_reads_checkpoints_and_skips_iterations_that_kept_theta(self):
        with tempfile.TemporaryDirectory() as tmp:
            keep = pathlib.Path(tmp) / "thetas"
            keep.mkdir()
            thetas = [[0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 1, 0], [2, 2, 0]]  # iteration 2 kept θ
            for i, t in enumerate(thetas):
                if i == 3:
                    continue  # a checkpoint the recorder missed
                doc = {"optimizer": {"iteration": i, "params": t}}
                (keep / f"iter-{i:08}.json").write_text(json.dumps(doc))
            r = step_span.measure(tmp, [1])
            self.assertEqual(r["missing_iterations"], [3])
            self.assertEqual((r["checkpoints"], r["steps"], r["params"]), (4, 2, 3))
            # steps (1,0,0) then (1,2,0) (iteration 2 to 4, across the gap): share 1/5 in the first.
            self.assertAlmostEqual(r["by_k"]["1"]["median"], 0.2)


if __name__ == "__main__":
    unittest.main()
