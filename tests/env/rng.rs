//! The host Philox streams the environments draw from (`compute::rng::HostStream`; the known-answer
//! test lives beside the generator): counter layout, stream independence, ranges,
//! and an exact serde round trip of a stream mid-block.

use relce_gpu::compute::rng::philox4x32_10;
use relce_gpu::env::HostStream;

#[test]
fn stream_layout_is_key_seed_counter_index_stream() {
    let seed = 0x0123_4567_89ab_cdefu64;
    let mut rng = HostStream::with_id(seed, 7);
    let key = [0x89ab_cdef, 0x0123_4567];
    let first: Vec<u32> = (0..8).map(|_| rng.next_u32()).collect();
    let mut want = philox4x32_10([0, 0, 7, 1], key).to_vec();
    want.extend(philox4x32_10([1, 0, 7, 1], key));
    assert_eq!(first, want);
}

#[test]
fn streams_and_seeds_differ() {
    let draw = |seed, stream| {
        let mut r = HostStream::with_id(seed, stream);
        (0..4).map(|_| r.next_u32()).collect::<Vec<_>>()
    };
    assert_ne!(draw(1, 0), draw(1, 1));
    assert_ne!(draw(1, 0), draw(2, 0));
    assert_eq!(draw(1, 0), draw(1, 0));
}

#[test]
fn uniform_normal_and_choice_stay_in_range() {
    let mut rng = HostStream::with_id(3, 0);
    let mut counts = [0usize; 5];
    let (mut sum, mut sum_sq) = (0.0, 0.0);
    let n = 20_000;
    for _ in 0..n {
        let u = rng.uniform_f64(-0.005, 0.005);
        assert!((-0.005..0.005).contains(&u), "uniform out of range: {u}");
        counts[rng.choose_index(5)] += 1;
        let z = rng.normal_f64();
        assert!(z.is_finite());
        sum += z;
        sum_sq += z * z;
    }
    for c in counts {
        assert!((3500..4500).contains(&c), "choice counts {counts:?} far from uniform");
    }
    let mean = sum / n as f64;
    let var = sum_sq / n as f64 - mean * mean;
    assert!(mean.abs() < 0.05 && (var - 1.0).abs() < 0.05, "normal mean {mean}, variance {var}");
}

#[test]
fn state_round_trips_through_serde_exactly() {
    let mut rng = HostStream::with_id(42, 3);
    for _ in 0..5 {
        rng.next_u32(); // mid-block
    }
    let json = serde_json::to_string(&rng).unwrap();
    let mut restored: HostStream = serde_json::from_str(&json).unwrap();
    assert_eq!(restored, rng);
    let a: Vec<u32> = (0..10).map(|_| rng.next_u32()).collect();
    let b: Vec<u32> = (0..10).map(|_| restored.next_u32()).collect();
    assert_eq!(a, b);
}
