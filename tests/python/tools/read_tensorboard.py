"""Print the scalars of a TensorBoard log folder as JSON {tag: [[step, value], ...]}, read with
TensorBoard's own EventAccumulator: the check that a run's event files are what TensorBoard
reads (crates/hdca-cli/tests/it/results.rs)."""

import json
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def main(logdir: str) -> None:
    acc = EventAccumulator(logdir, size_guidance={"scalars": 0})
    acc.Reload()
    out = {tag: [[e.step, e.value] for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
