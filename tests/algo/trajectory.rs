//! The trajectory buffer: windows stay inside their episode with masks covering exactly the
//! padding, context rows are never padding and episodes shorter than the context never items (no
//! batch at all while none is long enough), the terminal flag only on a terminated episode's last
//! transition, FIFO capacity, rejected malformed episodes, and deterministic sampling.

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
    // H = 5, K = 10: lengths shorter than the context, equal to the 15-row window and longer.
    let lengths = [(3, true), (15, false), (40, true), (1, false)];
    let buf = buffer(&lengths);
    let (items, windows, h, rows) = (64, 4, 5, 15);
    let batch = buf.sample(&mut HostStream::new(7, "test.trajectory"), items, windows, (h, rows - h)).unwrap();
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
            assert!(start + h <= t, "window start {start} leaves the context of an episode of {t} steps");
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
fn context_rows_are_never_padding_and_episodes_shorter_than_the_context_are_never_items() {
    // H = 5, K = 3: episodes shorter than the context (1, 4), as long as it (5), one step longer (6)
    // and long (20).
    let (h, k) = (5, 3);
    let lengths = [(4, true), (5, false), (6, true), (20, false), (1, false)];
    let buf = buffer(&lengths);
    let (items, windows, rows) = (300, 4, h + k);
    let batch = buf.sample(&mut HostStream::new(11, "test.trajectory"), items, windows, (h, k)).unwrap();
    let mut starts = vec![std::collections::BTreeSet::new(); lengths.len()];
    for item in 0..items {
        let e = batch.episodes[item];
        let t = lengths[e].0;
        assert!(t >= h, "item {item} is episode {e} of {t} < H = {h} steps");
        let ep = episode(e, t, lengths[e].1);
        for n in 0..windows {
            let w = item * windows + n;
            let start = batch.starts[w];
            starts[e].insert(start);
            for r in 0..h {
                let row = w * rows + r;
                assert_eq!(
                    (batch.state_mask[row], batch.action_mask[row]),
                    (1.0, 1.0),
                    "context row {r} of window {w}"
                );
                assert_eq!(batch.states[row * OBS..][..OBS], ep.states[(start + r) * OBS..][..OBS]);
                assert_eq!(batch.actions[row * ACT..][..ACT], ep.actions[(start + r) * ACT..][..ACT]);
            }
        }
    }
    // Every start that keeps the context inside the episode, [0, T − H], is drawn.
    for (e, &(t, _)) in lengths.iter().enumerate().filter(|(_, (t, _))| *t >= h) {
        assert_eq!(starts[e], (0..=t - h).collect(), "window starts in episode {e} of {t} steps");
    }
}

#[test]
fn without_an_episode_as_long_as_the_context_there_is_no_batch_and_no_draw() {
    let mut buf = buffer(&[(4, true), (1, false), (3, false)]);
    let mut stream = HostStream::new(5, "test.trajectory");
    let before = stream.clone();
    assert_eq!(buf.sample(&mut stream, 8, 2, (5, 3)), None, "no stored episode has H = 5 steps");
    assert_eq!(stream, before, "nothing drawn");
    assert_eq!(TrajectoryBuffer::new(OBS, ACT, 4).sample(&mut stream, 8, 2, (1, 3)), None, "an empty buffer");
    buf.push(episode(3, 5, false)).unwrap();
    let batch = buf.sample(&mut stream, 8, 2, (5, 3)).expect("an episode of H steps is stored");
    assert!(batch.episodes.iter().all(|&e| e == 3) && batch.starts.iter().all(|&s| s == 0));
}

#[test]
fn transitions_come_from_the_items_episode_and_only_terminations_are_terminal() {
    let lengths = [(2, true), (3, false), (1, true), (1, false)];
    let buf = buffer(&lengths);
    // H = 1: every episode is an item.
    let batch = buf.sample(&mut HostStream::new(3, "test.trajectory"), 200, 2, (1, 4)).unwrap();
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
    let draw = |seed| buf.sample(&mut HostStream::new(seed, "test.trajectory"), 8, 4, (5, 10)).unwrap();
    assert_eq!(draw(1), draw(1));
    assert_ne!(draw(1).starts, draw(2).starts);
}
