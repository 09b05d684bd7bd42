//! The simulation, the expert, rendering and the policy's shapes.

use sentinel_sim::demos::{TIME_LIMIT_STEPS, expert_episode};
use sentinel_sim::env::{FRAME_BYTES, FrameRenderer, PusherEnv};
use sentinel_sim::expert::Side;
use sentinel_sim::policy::{CHUNK_LEN, DEFAULT_WEIGHTS, DiffusionPolicy, OBS_HORIZON};
use sentinel_sim::split::Split;

#[test]
fn stepping_is_deterministic_for_a_seed() {
    let run = |seed: u64| {
        let mut env = PusherEnv::new(Split::InDistribution.params()).unwrap();
        let demo = expert_episode(&mut env, Split::InDistribution, seed);
        (demo.states, env.state())
    };
    let (a, fa) = run(7);
    let (b, fb) = run(7);
    assert_eq!(a, b, "same seed, same trajectory bit for bit");
    assert_eq!(fa, fb);
    let (c, _) = run(8);
    assert_ne!(a, c, "another seed starts elsewhere");
}

#[test]
fn the_expert_succeeds_from_its_starts_in_both_modes() {
    let mut env = PusherEnv::new(Split::InDistribution.params()).unwrap();
    let demos: Vec<_> = (0..40).map(|s| expert_episode(&mut env, Split::InDistribution, s)).collect();
    let failed: Vec<u64> = (0..40).filter(|&s| !demos[s as usize].success).collect();
    assert!(failed.is_empty(), "expert failed from seeds {failed:?}");
    for side in [Side::Left, Side::Right] {
        let n = demos.iter().filter(|d| d.side == side).count();
        assert!(n >= 10, "only {n} of 40 demos go {side:?}");
    }
    // The two modes really are different paths: the object passes the obstacle at x < 0 or > 0.
    for d in &demos {
        let mid = d.states.iter().find(|s| s[3] > 0.0).expect("the object passes y = 0");
        assert_eq!(mid[2] > 0.0, d.side == Side::Right, "object at {mid:?} for side {:?}", d.side);
        assert!(d.actions.len() < TIME_LIMIT_STEPS);
    }
}

#[test]
fn the_stuck_object_does_not_reach_the_goal_even_for_the_expert() {
    let mut env = PusherEnv::new(Split::StuckObject.params()).unwrap();
    let d = expert_episode(&mut env, Split::StuckObject, 3);
    assert!(!d.success);
    let moved = (d.states[0][2] - env.state()[2]).hypot(d.states[0][3] - env.state()[3]);
    assert!(moved < 0.15, "the stuck object moved {moved} m");
}

#[test]
fn the_moved_goal_is_reachable_for_an_expert_told_where_it_is_and_far_from_the_trained_goal() {
    use sentinel_sim::model::{GOAL, GOAL_RADIUS};
    use sentinel_sim::split::MOVED_GOAL;
    let mut env = PusherEnv::new(Split::MovedGoal.params()).unwrap();
    assert_eq!(env.params().goal, MOVED_GOAL);
    // The task is solvable: the scripted expert reaches the moved goal from both sides.
    let demos: Vec<_> = (0..10).map(|s| expert_episode(&mut env, Split::MovedGoal, s)).collect();
    assert!(demos.iter().all(|d| d.success), "{:?}", demos.iter().map(|d| d.success).collect::<Vec<_>>());
    assert!(demos.iter().any(|d| d.side == Side::Left) && demos.iter().any(|d| d.side == Side::Right));
    // An object left where the policy was trained to push it is not a success there.
    let apart = (MOVED_GOAL[0] - GOAL[0]).hypot(MOVED_GOAL[1] - GOAL[1]);
    assert!(apart > 4.0 * GOAL_RADIUS, "the goals are {apart} m apart");
}

#[test]
fn rendering_works_headless() {
    let mut env = PusherEnv::new(Split::InDistribution.params()).unwrap();
    let (start, _) = Split::InDistribution.start(1);
    env.reset(&start);
    let mut renderer = FrameRenderer::new(&env).expect("EGL renderer");
    let mut a = vec![0u8; FRAME_BYTES];
    env.render(&mut renderer, &mut a).unwrap();
    let first = &a[..3];
    assert!(a.chunks(3).any(|p| p != first), "frame is all one colour");
    // Distinct colours: table, obstacle (red), object (blue), goal (green), pusher (dark).
    let reddish = a.chunks(3).filter(|p| p[0] > 150 && p[1] < 90 && p[2] < 90).count();
    let bluish = a.chunks(3).filter(|p| p[2] > 150 && p[0] < 90).count();
    assert!(reddish > 100 && bluish > 100, "red {reddish}, blue {bluish} pixels");
    // The same state renders the same frame; a moved object renders a different one.
    let mut b = vec![0u8; FRAME_BYTES];
    env.render(&mut renderer, &mut b).unwrap();
    assert_eq!(a, b);
    for _ in 0..10 {
        env.step([start.object[0], start.object[1]]);
    }
    env.render(&mut renderer, &mut b).unwrap();
    assert_ne!(a, b);
}

#[test]
fn the_trained_policy_loads_and_samples_the_right_shapes() {
    let mut policy = DiffusionPolicy::load(std::path::Path::new(DEFAULT_WEIGHTS), 5).expect("committed weights load");
    let (start, _) = Split::InDistribution.start(11);
    let s = [start.pusher[0], start.pusher[1], start.object[0], start.object[1]];
    let history = [s; OBS_HORIZON];
    let batch = 32;
    let mut out = vec![f32::NAN; batch * CHUNK_LEN];
    policy.sample(&history, batch, &mut out).unwrap();
    assert!(out.iter().all(|v| v.is_finite() && v.abs() < 0.7), "targets stay near the arena");
    // Samples differ (it is a distribution), and the first step starts near the pusher.
    let chunk = |i: usize| &out[i * CHUNK_LEN..(i + 1) * CHUNK_LEN];
    assert_ne!(chunk(0), chunk(1));
    let mean_first: f64 =
        (0..batch).map(|i| (chunk(i)[0] as f64 - s[0]).hypot(chunk(i)[1] as f64 - s[1])).sum::<f64>() / batch as f64;
    assert!(mean_first < 0.1, "first targets are {mean_first} m from the pusher on average");
    // Same seed, same samples.
    let mut again = DiffusionPolicy::load(std::path::Path::new(DEFAULT_WEIGHTS), 5).unwrap();
    let mut out2 = vec![0.0; batch * CHUNK_LEN];
    again.sample(&history, batch, &mut out2).unwrap();
    assert_eq!(out, out2);
}

#[test]
fn a_truncated_weights_file_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.safetensors");
    std::fs::write(&p, b"not safetensors").unwrap();
    let err = DiffusionPolicy::load(&p, 0).err().expect("refused");
    assert!(err.to_string().contains("candle"), "{err}");
}
