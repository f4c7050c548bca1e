//! The environments' Philox4x32-10 streams: Random123's known answers, stream independence, ranges,
//! and an exact serde round trip of a stream mid-block.

use relce_gpu::env::Philox;
use relce_gpu::env::rng::philox4x32_10;

#[test]
fn philox_matches_random123_known_answers() {
    // Random123 tests/kat_vectors, philox4x32 10.
    assert_eq!(
        philox4x32_10([0; 4], [0; 2]),
        [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8]
    );
    assert_eq!(
        philox4x32_10([u32::MAX; 4], [u32::MAX; 2]),
        [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd]
    );
    assert_eq!(
        philox4x32_10(
            [0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344],
            [0xa4093822, 0x299f31d0]
        ),
        [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1]
    );
}

#[test]
fn stream_layout_is_key_seed_counter_index_stream() {
    let seed = 0x0123_4567_89ab_cdefu64;
    let mut rng = Philox::new(seed, 7);
    let key = [0x89ab_cdef, 0x0123_4567];
    let first: Vec<u32> = (0..8).map(|_| rng.next_u32()).collect();
    let mut want = philox4x32_10([0, 0, 7, 0], key).to_vec();
    want.extend(philox4x32_10([1, 0, 7, 0], key));
    assert_eq!(first, want);
}

#[test]
fn streams_and_seeds_differ() {
    let draw = |seed, stream| {
        let mut r = Philox::new(seed, stream);
        (0..4).map(|_| r.next_u32()).collect::<Vec<_>>()
    };
    assert_ne!(draw(1, 0), draw(1, 1));
    assert_ne!(draw(1, 0), draw(2, 0));
    assert_eq!(draw(1, 0), draw(1, 0));
}

#[test]
fn uniform_normal_and_choice_stay_in_range() {
    let mut rng = Philox::new(3, 0);
    let mut counts = [0usize; 5];
    let (mut sum, mut sum_sq) = (0.0, 0.0);
    let n = 20_000;
    for _ in 0..n {
        let u = rng.uniform_f64(-0.005, 0.005);
        assert!((-0.005..0.005).contains(&u), "uniform out of range: {u}");
        counts[rng.choose_index(5)] += 1;
        let z = rng.normal();
        assert!(z.is_finite());
        sum += z;
        sum_sq += z * z;
    }
    for c in counts {
        assert!(
            (3500..4500).contains(&c),
            "choice counts {counts:?} far from uniform"
        );
    }
    let mean = sum / n as f64;
    let var = sum_sq / n as f64 - mean * mean;
    assert!(
        mean.abs() < 0.05 && (var - 1.0).abs() < 0.05,
        "normal mean {mean}, variance {var}"
    );
}

#[test]
fn state_round_trips_through_serde_exactly() {
    let mut rng = Philox::new(42, 3);
    for _ in 0..5 {
        rng.next_u32(); // mid-block
    }
    let json = serde_json::to_string(&rng).unwrap();
    let mut restored: Philox = serde_json::from_str(&json).unwrap();
    assert_eq!(restored, rng);
    let a: Vec<u32> = (0..10).map(|_| rng.next_u32()).collect();
    let b: Vec<u32> = (0..10).map(|_| restored.next_u32()).collect();
    assert_eq!(a, b);
}
