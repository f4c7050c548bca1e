//! Philox4x32-10, the one random generator of relce-gpu (Salmon et al., "Parallel random numbers:
//! as easy as 1, 2, 3", SC 2011). It is counter-based: a 128-bit counter and a 64-bit key map to
//! four independent 32-bit words, so a GPU thread and a CPU loop that use the same counter get the
//! same numbers. `shaders/random.wgsl` implements the same functions word for word.
//!
//! Counter layout: device `Random` kernels use `[element, draw, stream, 0]`; host streams use
//! `[block lo, block hi, stream, 1]`, so the two families never collide.

use serde::{Deserialize, Serialize};

const M0: u32 = 0xD251_1F53;
const M1: u32 = 0xCD9E_8D57;
const W0: u32 = 0x9E37_79B9;
const W1: u32 = 0xBB67_AE85;

/// 2⁻²⁴: turns the top 24 bits of a word into a float in [0, 1) exactly.
const INV_2_24: f32 = 1.0 / 16_777_216.0;

/// The Philox4x32-10 bijection of `counter` under `key`.
pub fn philox4x32_10(counter: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    let mut c = counter;
    let mut k = key;
    for round in 0..10 {
        if round > 0 {
            k = [k[0].wrapping_add(W0), k[1].wrapping_add(W1)];
        }
        let p0 = u64::from(M0) * u64::from(c[0]);
        let p1 = u64::from(M1) * u64::from(c[2]);
        let (hi0, lo0) = ((p0 >> 32) as u32, p0 as u32);
        let (hi1, lo1) = ((p1 >> 32) as u32, p1 as u32);
        c = [hi1 ^ c[1] ^ k[0], lo1, hi0 ^ c[3] ^ k[1], lo0];
    }
    c
}

/// The Philox key of a master seed.
pub fn key_of_seed(seed: u64) -> [u32; 2] {
    [seed as u32, (seed >> 32) as u32]
}

/// A stable 32-bit id for a stream name (FNV-1a), so streams are named, not numbered.
pub fn stream_id(name: &str) -> u32 {
    name.bytes().fold(0x811C_9DC5u32, |h, b| (h ^ u32::from(b)).wrapping_mul(0x0100_0193))
}

/// Uniform in [0, 1) from the top 24 bits of a word.
pub fn unit_f32(word: u32) -> f32 {
    (word >> 8) as f32 * INV_2_24
}

/// One standard normal from the first two words of a block (Box–Muller, cosine branch).
pub fn normal_from_block(block: [u32; 4]) -> f32 {
    let u1 = ((block[0] >> 8) + 1) as f32 * INV_2_24; // (0, 1]: ln never sees 0
    let u2 = unit_f32(block[1]);
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// Uniform integer in [0, n) from one word (multiply-high; bias below 2⁻³² · n).
pub fn index_from_word(word: u32, n: u32) -> u32 {
    ((u64::from(word) * u64::from(n)) >> 32) as u32
}

/// The block a device `Random` kernel uses for element `i` of draw `draw`.
pub fn device_block(key: [u32; 2], stream: u32, draw: u32, i: u32) -> [u32; 4] {
    philox4x32_10([i, draw, stream, 0], key)
}

/// A host-side stream: a key, a stream id and a block position. Its state is plain data, so it
/// goes into checkpoints as is.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct HostStream {
    key: [u32; 2],
    stream: u32,
    block: u64,
    /// Words of the current block not yet handed out (index into it).
    used: u8,
    current: [u32; 4],
}

impl HostStream {
    /// The stream `name` of master seed `seed`.
    pub fn new(seed: u64, name: &str) -> Self {
        HostStream::with_id(seed, stream_id(name))
    }

    /// The stream with numeric id `stream` (for families of streams, e.g. one per environment).
    pub fn with_id(seed: u64, stream: u32) -> Self {
        HostStream { key: key_of_seed(seed), stream, block: 0, used: 4, current: [0; 4] }
    }

    pub fn next_u32(&mut self) -> u32 {
        if self.used == 4 {
            self.current = philox4x32_10([self.block as u32, (self.block >> 32) as u32, self.stream, 1], self.key);
            self.block += 1;
            self.used = 0;
        }
        let word = self.current[usize::from(self.used)];
        self.used += 1;
        word
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * unit_f32(self.next_u32())
    }

    /// A standard normal (two words).
    pub fn normal(&mut self) -> f32 {
        let block = [self.next_u32(), self.next_u32(), 0, 0];
        normal_from_block(block)
    }

    /// Uniform integer in [0, n).
    pub fn index(&mut self, n: u32) -> u32 {
        index_from_word(self.next_u32(), n)
    }

    /// Uniform in [0, 1) with 53 random bits (two words).
    pub fn next_f64(&mut self) -> f64 {
        let hi = u64::from(self.next_u32() >> 5); // 27 bits
        let lo = u64::from(self.next_u32() >> 6); // 26 bits
        ((hi << 26) | lo) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi) in f64 (numpy's `uniform(lo, hi)`: `lo + (hi − lo)·u`).
    pub fn uniform_f64(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }

    /// A standard normal in f64 (Box–Muller on two f64 uniforms, cosine branch).
    pub fn normal_f64(&mut self) -> f64 {
        let u1 = 1.0 - self.next_f64(); // (0, 1]: ln is finite
        let u2 = self.next_f64();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// A uniformly chosen index in `0..n`, unbiased (Lemire's multiply with rejection); n > 0.
    pub fn choose_index(&mut self, n: usize) -> usize {
        assert!(n > 0 && n <= u32::MAX as usize, "choose_index should get 0 < n <= u32::MAX, got {n}");
        let n = n as u32;
        let threshold = n.wrapping_neg() % n; // 2^32 mod n
        loop {
            let m = u64::from(self.next_u32()) * u64::from(n);
            if (m as u32) >= threshold {
                return (m >> 32) as usize;
            }
        }
    }
}

/// PyTorch's default `nn.Linear`/`nn.Conv1d` init: U(±1/√fan_in) for weights and biases.
pub fn uniform_fan_in(stream: &mut HostStream, len: usize, fan_in: usize) -> Vec<f32> {
    let bound = 1.0 / (fan_in as f32).sqrt();
    (0..len).map(|_| stream.uniform(-bound, bound)).collect()
}

/// torch `xavier_uniform_(gain = 1)`: U(±√(6/(fan_in + fan_out))).
pub fn xavier_uniform(stream: &mut HostStream, len: usize, fan_in: usize, fan_out: usize) -> Vec<f32> {
    let bound = (6.0 / (fan_in + fan_out) as f32).sqrt();
    (0..len).map(|_| stream.uniform(-bound, bound)).collect()
}

/// The dynamics-ensemble init: normal with std 1/(2√fan_in), redrawing values beyond two std.
pub fn truncated_normal_fan_in(stream: &mut HostStream, len: usize, fan_in: usize) -> Vec<f32> {
    let std = 1.0 / (2.0 * (fan_in as f32).sqrt());
    (0..len)
        .map(|_| {
            loop {
                let z = stream.normal();
                if z.abs() <= 2.0 {
                    break z * std;
                }
            }
        })
        .collect()
}

/// torch `orthogonal_(gain = 1)` of a (rows, cols) weight, row-major as PyTorch holds it: a
/// standard normal matrix (f32 draws, row-major), transposed when wide, QR-factorised and
/// sign-corrected by diag(R), transposed back. The QR is modified Gram–Schmidt in f64, whose R has
/// a positive diagonal already: it is the factorisation PyTorch's sign correction arrives at. The
/// result has orthonormal columns when rows ≥ cols, else orthonormal rows.
pub fn orthogonal(stream: &mut HostStream, rows: usize, cols: usize) -> Vec<f32> {
    let draws: Vec<f64> = (0..rows * cols).map(|_| f64::from(stream.normal())).collect();
    // A (tall, thin) column by column: column j of A is column j of the draws, or row j when wide.
    let (tall, thin) = (rows.max(cols), rows.min(cols));
    let at = |r: usize, c: usize| if rows >= cols { draws[r * cols + c] } else { draws[c * cols + r] };
    let mut q: Vec<Vec<f64>> = (0..thin).map(|c| (0..tall).map(|r| at(r, c)).collect()).collect();
    for j in 0..thin {
        for i in 0..j {
            let dot: f64 = q[i].iter().zip(&q[j]).map(|(a, b)| a * b).sum();
            let (done, rest) = q.split_at_mut(j);
            rest[0].iter_mut().zip(&done[i]).for_each(|(v, u)| *v -= dot * u);
        }
        let norm = q[j].iter().map(|v| v * v).sum::<f64>().sqrt();
        q[j].iter_mut().for_each(|v| *v /= norm);
    }
    let mut out = vec![0.0f32; rows * cols];
    for (c, column) in q.iter().enumerate() {
        for (r, &v) in column.iter().enumerate() {
            let (row, col) = if rows >= cols { (r, c) } else { (c, r) };
            out[row * cols + col] = v as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Known-answer vectors from the Random123 distribution (kat_vectors, philox4x32_10).
    #[test]
    fn philox_matches_random123_known_answers() {
        assert_eq!(philox4x32_10([0; 4], [0; 2]), [0x6627_e8d5, 0xe169_c58d, 0xbc57_ac4c, 0x9b00_dbd8]);
        assert_eq!(philox4x32_10([u32::MAX; 4], [u32::MAX; 2]), [0x408f_276d, 0x41c8_3b0e, 0xa20b_c7c6, 0x6d54_51fd]);
        assert_eq!(
            philox4x32_10([0x243f_6a88, 0x85a3_08d3, 0x1319_8a2e, 0x0370_7344], [0xa409_3822, 0x299f_31d0]),
            [0xd16c_fe09, 0x94fd_cceb, 0x5001_e420, 0x2412_6ea1]
        );
    }
}
