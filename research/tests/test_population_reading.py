"""hdca_research.population_reading: which member a population keeps and when it succeeds (synthetic runs)."""

import json
import os
import tempfile
import unittest

from hdca_research import population_reading

M = 1_000_000


def run_dir(root, name, means, verified_at=None):
    """A run folder whose iterations end every 0.25M env steps with the given current means."""
    d = os.path.join(root, name)
    os.makedirs(d)
    with open(os.path.join(d, "metrics.jsonl"), "w") as f:
        for i, m in enumerate(means):
            f.write(json.dumps({"iteration": i, "env_steps": (i + 1) * M // 4, "mean": m}) + "\n")
    status = {"state": "finished", "env_steps": verified_at or len(means) * M // 4}
    if verified_at:
        status["verified"] = {"episodes": 100, "mean": 3500.0}
    with open(os.path.join(d, "status.json"), "w") as f:
        json.dump(status, f)


class PopulationReading(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        root = self.tmp.name
        # "seed1" climbs faster and verifies at 2M; "seed2" is ahead at 0.5M and never verifies.
        run_dir(root, "seed1", [100, 200, 300, 400, 500, 600, 700, 800], verified_at=2 * M)
        run_dir(root, "seed2", [150, 250, 260, 270, 280, 290, 300, 310, 320, 330, 340, 350, 360, 370, 380, 390, 400, 410, 420, 430])
        self.win, self.lose = population_reading.load(root)

    def tearDown(self):
        self.tmp.cleanup()

    def test_the_member_that_measured_best_at_its_share_is_kept(self):
        # At 0.75M seed1 measured 300 against seed2's 260: seed1 is kept and verifies at 2M of
        # its own, after seed2's 0.75M.
        self.assertTrue(population_reading.success([self.lose, self.win], 0.75 * M, 5 * M))
        self.assertTrue(population_reading.success([self.win, self.lose], 0.75 * M, 5 * M))
        # At 0.5M seed2 is ahead (250 against 200), so it is kept, and it never verifies.
        self.assertFalse(population_reading.success([self.win, self.lose], 0.5 * M, 5 * M))

    def test_the_other_members_shares_count_in_the_budget(self):
        # seed2's 0.75M plus seed1's 2M is 2.75M.
        self.assertTrue(population_reading.success([self.lose, self.win], 0.75 * M, 2.75 * M))
        self.assertFalse(population_reading.success([self.lose, self.win], 0.75 * M, 2.7 * M))

    def test_a_member_that_verifies_within_its_share_ends_the_population(self):
        # With a 2M share seed1 verifies during its own turn: after seed2's 2M, 4M in all.
        self.assertTrue(population_reading.success([self.lose, self.win], 2 * M, 4 * M))
        self.assertFalse(population_reading.success([self.lose, self.win], 2 * M, 3.9 * M))
        self.assertTrue(population_reading.success([self.win, self.lose], 2 * M, 2 * M))

    def test_a_member_that_verified_after_the_budget_did_not_verify(self):
        # A run that verified in the iteration that crossed B (5.25M > 5M) is no verified stop
        # under B, as in the study's report (study.verified_within_budget); one at B is.
        with tempfile.TemporaryDirectory() as root:
            run_dir(root, "seed1", [100.0] * 21, verified_at=21 * M // 4)
            run_dir(root, "seed2", [100.0] * 20, verified_at=5 * M)
            late, at_budget = population_reading.load(root, 5 * M)
            self.assertIsNone(late[2])
            self.assertEqual(at_budget[2], 5 * M)
            self.assertEqual(population_reading.load(root)[0][2], 21 * M // 4)  # no budget given
            self.assertFalse(population_reading.success([late], 5.25 * M, 5 * M))
            self.assertTrue(population_reading.success([at_budget], 5 * M, 5 * M))


if __name__ == "__main__":
    unittest.main()
