"""Print {"frames", "width", "height", "distinct"} of a video file, decoded with imageio's ffmpeg
(crates/hdca-cli/tests/it/results.rs checks `eval --video` with it)."""

import json
import sys

import imageio.v2 as imageio
import numpy as np


def main(path: str) -> None:
    reader = imageio.get_reader(path)
    frames, shape, first, distinct = 0, None, None, 0
    for f in reader:
        f = np.asarray(f)
        shape = f.shape
        if first is None:
            first = f
        elif not np.array_equal(f, first):
            distinct += 1
        frames += 1
    reader.close()
    json.dump({"frames": frames, "width": shape[1], "height": shape[0], "distinct": distinct}, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
