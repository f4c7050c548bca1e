//! The environments' seeded random streams: Philox4x32-10 (Salmon et al. 2011, "Parallel random numbers:
//! as easy as 1, 2, 3"), counter-based, so each environment's reset noise and perturbation draws come from
//! a stream of their own that no other environment or thread count can shift.
//!
//! Key = the seed (low, high 32 bits); counter = [block index low, block index high, stream, 0]; each block
//! yields four `u32`s, used in order. The whole state is a few integers and serialises with serde (for
//! checkpoints). This file owns the generator and the few draws the environments need; it knows nothing
//! about tasks. (To be unified with the compute core's Philox, which uses the same construction.)

use serde::{Deserialize, Serialize};

const M0: u32 = 0xD251_1F53;
const M1: u32 = 0xCD9E_8D57;
const W0: u32 = 0x9E37_79B9;
const W1: u32 = 0xBB67_AE85;

/// The Philox4x32-10 bijection of one 128-bit counter under a 64-bit key.
pub fn philox4x32_10(counter: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    let (mut c, mut k) = (counter, key);
    for round in 0..10 {
        if round > 0 {
            k = [k[0].wrapping_add(W0), k[1].wrapping_add(W1)];
        }
        let p0 = u64::from(M0) * u64::from(c[0]);
        let p1 = u64::from(M1) * u64::from(c[2]);
        c = [
            (p1 >> 32) as u32 ^ c[1] ^ k[0],
            p1 as u32,
            (p0 >> 32) as u32 ^ c[3] ^ k[1],
            p0 as u32,
        ];
    }
    c
}

/// One seeded stream of random numbers. Equal `(seed, stream)` give equal sequences on every machine.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Philox {
    seed: u64,
    stream: u32,
    /// Index of the next block to generate.
    block: u64,
    /// The current block's outputs and how many of them are used.
    buf: [u32; 4],
    used: u8,
}

impl Philox {
    /// The stream `stream` of the generator keyed by `seed`.
    pub fn new(seed: u64, stream: u32) -> Philox {
        Philox {
            seed,
            stream,
            block: 0,
            buf: [0; 4],
            used: 4,
        }
    }

    /// The next 32 random bits.
    pub fn next_u32(&mut self) -> u32 {
        if self.used == 4 {
            let key = [self.seed as u32, (self.seed >> 32) as u32];
            self.buf = philox4x32_10(
                [self.block as u32, (self.block >> 32) as u32, self.stream, 0],
                key,
            );
            self.block += 1;
            self.used = 0;
        }
        let x = self.buf[self.used as usize];
        self.used += 1;
        x
    }

    /// Uniform in [0, 1) with 53 random bits.
    pub fn next_f64(&mut self) -> f64 {
        let hi = u64::from(self.next_u32() >> 5); // 27 bits
        let lo = u64::from(self.next_u32() >> 6); // 26 bits
        ((hi << 26) | lo) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi) (numpy's `uniform(lo, hi)`: `lo + (hi - lo) * u`).
    pub fn uniform_f64(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }

    /// Standard normal (Box-Muller; one draw uses two uniforms, the second value is not kept).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.next_f64(); // (0, 1]: ln is finite
        let u2 = self.next_f64();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// A uniformly chosen index in `0..n` (unbiased: Lemire's multiply with rejection). `n` must be > 0.
    pub fn choose_index(&mut self, n: usize) -> usize {
        assert!(
            n > 0 && n <= u32::MAX as usize,
            "choose_index should get 0 < n <= u32::MAX, got {n}"
        );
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
