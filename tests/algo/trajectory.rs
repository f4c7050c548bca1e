//! The trajectory buffer: windows stay inside their episode with masks covering exactly the
//! padding, the terminal flag only on a terminated episode's last transition, FIFO capacity,
//! rejected malformed episodes, and deterministic sampling.

use relce_gpu::algo::relce::trajectory::{Episode, TrajectoryBuffer};
use relce_gpu::compute::rng::HostStream;

const OBS: usize = 3;
const ACT: usize = 2;

/// An episode of `t` steps whose every value encodes (episode, row, column) so copies can be traced.
fn episode(id: usize, t: usize, terminated: bool) -> Episode {
    let value = |row: usize, col: usize| (id * 1000 + row * 10 + col) as f32 + 0.5;
    Episode {
        states: (0..=t).flat_map(|r| (0..OBS).map(move |c| value(r, c))).collect(),
        actions: (0..t).flat_map(|r| (0..ACT).map(move |c| -value(r, c))).collect(),
        rewards: (0..t).map(|r| value(r, 9)).collect(),
        terminated,
    }
}

fn buffer(lengths: &[(usize, bool)]) -> TrajectoryBuffer {
    let mut buf = TrajectoryBuffer::new(OBS, ACT, TrajectoryBuffer::DEFAULT_CAPACITY);
    for (id, &(t, terminated)) in lengths.iter().enumerate() {
        buf.push(episode(id, t, terminated)).unwrap();
    }
    buf
}

#[test]
fn windows_stay_inside_their_episode_and_masks_cover_exactly_the_padding() {
    // Lengths shorter than, equal to and longer than the 15-row window.
    let lengths = [(3, true), (15, false), (40, true), (1, false)];
    let buf = buffer(&lengths);
    let (items, windows, rows) = (64, 4, 15);
    let batch = buf.sample(&mut HostStream::new(7, "test.trajectory"), items, windows, rows);
    assert_eq!(batch.states.len(), items * windows * rows * OBS);
    assert_eq!(batch.actions.len(), items * windows * rows * ACT);
    let mut padded_windows = 0;
    for item in 0..items {
        let e = batch.episodes[item];
        let t = lengths[e].0;
        let ep = episode(e, t, lengths[e].1);
        for n in 0..windows {
            let w = item * windows + n;
            let start = batch.starts[w];
            assert!(start < t, "window start {start} outside an episode of {t} steps");
            for r in 0..rows {
                let row = w * rows + r;
                let (state_real, action_real) = (start + r <= t, start + r < t);
                assert_eq!(batch.state_mask[row], if state_real { 1.0 } else { 0.0 }, "state mask at {w}/{r}");
                assert_eq!(batch.action_mask[row], if action_real { 1.0 } else { 0.0 }, "action mask at {w}/{r}");
                let s = &batch.states[row * OBS..][..OBS];
                let want: &[f32] = if state_real { &ep.states[(start + r) * OBS..][..OBS] } else { &[0.0; OBS] };
                assert_eq!(s, want, "state row {r} of window {w} (episode {e}, start {start})");
                let a = &batch.actions[row * ACT..][..ACT];
                let want: &[f32] = if action_real { &ep.actions[(start + r) * ACT..][..ACT] } else { &[0.0; ACT] };
                assert_eq!(a, want, "action row {r} of window {w}");
            }
            padded_windows += usize::from(start + rows > t + 1);
        }
    }
    assert!(padded_windows > 0, "the sample should include padded windows");
}

#[test]
fn transitions_come_from_the_items_episode_and_only_terminations_are_terminal() {
    let lengths = [(2, true), (3, false), (1, true), (1, false)];
    let buf = buffer(&lengths);
    let batch = buf.sample(&mut HostStream::new(3, "test.trajectory"), 200, 2, 5);
    let tr = &batch.transitions;
    assert_eq!(tr.len(), 200);
    let mut seen_terminal = false;
    for item in 0..200 {
        let e = batch.episodes[item];
        let (t, terminated) = lengths[e];
        let ep = episode(e, t, terminated);
        // The state's row is encoded in its value: recover the step index.
        let i = (0..t).find(|&i| ep.states[i * OBS..][..OBS] == tr.obs[item * OBS..][..OBS]).expect("a state of it");
        assert_eq!(tr.next_obs[item * OBS..][..OBS], ep.states[(i + 1) * OBS..][..OBS]);
        assert_eq!(tr.action[item * ACT..][..ACT], ep.actions[i * ACT..][..ACT]);
        assert_eq!(tr.reward[item], ep.rewards[i]);
        let want = if terminated && i + 1 == t { 1.0 } else { 0.0 };
        assert_eq!(tr.terminated[item], want, "episode {e} (terminated {terminated}) step {i} of {t}");
        seen_terminal |= want == 1.0;
    }
    assert!(seen_terminal, "the sample should include terminal transitions");
}

#[test]
fn the_buffer_drops_the_oldest_episode_when_full_and_rejects_malformed_ones() {
    let mut buf = TrajectoryBuffer::new(OBS, ACT, 2);
    for id in 0..3 {
        buf.push(episode(id, 4 + id, false)).unwrap();
    }
    assert_eq!(buf.len(), 2);
    let kept: Vec<usize> = buf.episodes().map(Episode::len).collect();
    assert_eq!(kept, [5, 6], "the first episode should have been dropped");
    let mut bad = episode(9, 4, true);
    bad.states.pop();
    assert!(buf.push(bad).is_err());
    assert!(buf.push(episode(9, 0, true)).is_err(), "an episode needs a step");
}

#[test]
fn sampling_is_deterministic_in_the_stream() {
    let buf = buffer(&[(5, true), (30, false), (12, false)]);
    let draw = |seed| buf.sample(&mut HostStream::new(seed, "test.trajectory"), 8, 4, 15);
    assert_eq!(draw(1), draw(1));
    assert_ne!(draw(1).starts, draw(2).starts);
}
