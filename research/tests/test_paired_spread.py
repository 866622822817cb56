"""hdca_research.paired_spread: the perturbation and the paired statistics (no simulator)."""

import math
import random
import unittest

from hdca_research import paired_spread

POLICY = {"layers": [{"weight": [[0.0, 1.0], [2.0, 3.0]], "bias": [0.5, -0.5]}, {"weight": [[1.0, 1.0]], "bias": None}]}


class Perturb(unittest.TestCase):
    def test_every_weight_and_bias_moves_within_the_radius_and_the_original_is_kept(self):
        out = paired_spread.perturb(POLICY, 0.1, random.Random(3))
        self.assertEqual(POLICY["layers"][0]["weight"], [[0.0, 1.0], [2.0, 3.0]])
        before = [w for layer in POLICY["layers"] for row in layer["weight"] for w in row] + [0.5, -0.5]
        after = [w for layer in out["layers"] for row in layer["weight"] for w in row] + out["layers"][0]["bias"]
        self.assertEqual(len(before), len(after))
        for x, y in zip(before, after):
            self.assertNotEqual(x, y)
            self.assertLessEqual(abs(x - y), 0.1)
        self.assertIsNone(out["layers"][1]["bias"])

    def test_the_same_seed_gives_the_same_copy(self):
        self.assertEqual(paired_spread.perturb(POLICY, 0.2, random.Random(5)), paired_spread.perturb(POLICY, 0.2, random.Random(5)))


class PairedStats(unittest.TestCase):
    def test_a_shifted_copy_has_no_paired_spread(self):
        a = [10.0, -20.0, 35.0, 0.0]
        s = paired_spread.paired_stats(a, [x + 5.0 for x in a])
        self.assertAlmostEqual(s["diff_mean"], 5.0)
        self.assertAlmostEqual(s["diff_std"], 0.0)
        self.assertAlmostEqual(s["corr"], 1.0)
        self.assertAlmostEqual(s["independent_diff_std"], math.sqrt(2) * paired_spread.statistics.stdev(a))

    def test_unequal_or_short_lists_are_refused(self):
        with self.assertRaises(ValueError):
            paired_spread.paired_stats([1.0, 2.0], [1.0])
        with self.assertRaises(ValueError):
            paired_spread.paired_stats([1.0], [1.0])


if __name__ == "__main__":
    unittest.main()
