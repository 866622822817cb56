"""hdca-core's counter-based random streams (crates/hdca-core/src/draws.rs), bit for bit.

A rollout seed or a dense-noise seed is a 64-bit key; its stream is ChaCha8 (rand_chacha's
ChaCha8Rng: 64-bit block counter, stream 0) seeded with four SplitMix64 outputs of the key.
Python workers need it for two things a Rust worker does: the reset noise of the native MuJoCo
tasks (so a Python worker's episode is the Rust worker's episode) and the dense perturbations of
the ARS/ES/GLD jobs. tests/data/draws_vectors.json (written by hdca-core) checks the bits.

Transcendentals go through ``math`` (the C library, as Rust's f64 methods do), never numpy's
vectorised versions, whose last bits may differ.
"""

import math

import numpy as np

M64 = (1 << 64) - 1
TAU = 2.0 * math.pi


def mix64(z: int) -> int:
    """SplitMix64 finaliser (draws::mix64)."""
    z = (z + 0x9E3779B97F4A7C15) & M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
    return z ^ (z >> 31)


def derive(seed: int, path: list[int]) -> int:
    """draws::derive: a 64-bit key from a seed and a path."""
    h = mix64(seed ^ 0x686463612D666172)
    for i, p in enumerate(path):
        h = mix64(h ^ mix64((p + (i + 1) * 0xA24BAED4963EE407) & M64))
    return h


def _rotl(x, n):
    return (x << np.uint32(n)) | (x >> np.uint32(32 - n))


def chacha8_blocks(key, counter, n):
    """``n`` ChaCha8 blocks from block ``counter`` on, as one uint32 array (16 words per block)."""
    ctr = np.arange(counter, counter + n, dtype=np.uint64)
    x = [np.full(n, w, dtype=np.uint32) for w in (0x61707865, 0x3320646E, 0x79622D32, 0x6B206574)]
    x += [np.full(n, w, dtype=np.uint32) for w in key]
    x += [(ctr & np.uint64(0xFFFFFFFF)).astype(np.uint32), (ctr >> np.uint64(32)).astype(np.uint32)]
    x += [np.zeros(n, np.uint32), np.zeros(n, np.uint32)]
    s = [v.copy() for v in x]

    def qr(a, b, c, d):
        s[a] += s[b]
        s[d] = _rotl(s[d] ^ s[a], 16)
        s[c] += s[d]
        s[b] = _rotl(s[b] ^ s[c], 12)
        s[a] += s[b]
        s[d] = _rotl(s[d] ^ s[a], 8)
        s[c] += s[d]
        s[b] = _rotl(s[b] ^ s[c], 7)

    with np.errstate(over="ignore"):
        for _ in range(4):  # 8 rounds: 4 column + 4 diagonal
            qr(0, 4, 8, 12)
            qr(1, 5, 9, 13)
            qr(2, 6, 10, 14)
            qr(3, 7, 11, 15)
            qr(0, 5, 10, 15)
            qr(1, 6, 11, 12)
            qr(2, 7, 8, 13)
            qr(3, 4, 9, 14)
        out = np.stack([s[i] + x[i] for i in range(16)], axis=1)
    return out.reshape(-1)


class Stream:
    """draws::Stream::from_key(key): next_u64, unit, uniform, normal."""

    def __init__(self, key):
        words = []
        z = key & M64
        for _ in range(4):
            z = mix64(z)
            words += [z & 0xFFFFFFFF, z >> 32]  # little-endian bytes of each u64
        self.key = words
        self.counter = 0
        self.buf = []
        self.pos = 0

    def _refill(self, at_least):
        n = max(4, (2 * at_least + 15) // 16)
        w = chacha8_blocks(self.key, self.counter, n).astype(np.uint64)
        self.counter += n
        self.buf = ((w[1::2] << np.uint64(32)) | w[0::2]).tolist()
        self.pos = 0

    def next_u64(self) -> int:
        if self.pos >= len(self.buf):
            self._refill(1)
        v = self.buf[self.pos]
        self.pos += 1
        return v

    def reserve(self, count):
        """Make sure the next ``count`` draws are generated in one vectorised call."""
        if len(self.buf) - self.pos < count:
            rest = self.buf[self.pos :]
            self._refill(count - len(rest))
            self.buf = rest + self.buf

    def unit(self) -> float:
        return (self.next_u64() >> 11) * (1.0 / (1 << 53))

    def uniform(self, lo: float, hi: float) -> float:
        return lo + (hi - lo) * self.unit()

    def normal(self) -> float:
        u1 = 1.0 - self.unit()
        u2 = self.unit()
        return math.sqrt(-2.0 * math.log(u1)) * math.cos(TAU * u2)


def dense_noise(seed: int, scale: float, ball: bool, dim: int) -> np.ndarray:
    """baselines::dense_noise: scale * N(0, I), or scale * a uniform point of the unit ball."""
    rng = Stream(seed)
    rng.reserve(2 * dim + 1)
    v = [rng.normal() for _ in range(dim)]
    if ball:
        sq = 0.0
        for x in v:  # sequential, as Rust's Iterator::sum
            sq += x * x
        norm = max(math.sqrt(sq), 2.2250738585072014e-308)
        radius = rng.unit() ** (1.0 / dim)
        f = radius / norm
        v = [x * f for x in v]
    return np.asarray(v, dtype=np.float64) * scale
