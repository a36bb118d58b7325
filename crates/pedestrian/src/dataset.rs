//! Training examples from ETH/UCY recordings: every pedestrian at every step
//! where its scene window and next step exist, as a [`WindowedDataset`] of
//! pedestrian scenes, and the benchmark windows as crowds.

use crate::eth_ucy::{OBS_STEPS, PRED_STEPS, Recording, WINDOW_STEPS, Window};
use gantrack_core::dataset::WindowedDataset;
use gantrack_core::systems::DynamicSystem;
use gantrack_core::systems::pedestrian::{Crowd, HISTORY_STEPS, PedestrianScene};

/// A recording as a crowd: one agent per pedestrian id (ascending), one step
/// per frame index.
pub fn recording_crowd(rec: &Recording) -> (Crowd, Vec<i64>) {
    let mut ids: Vec<i64> = rec.detections.iter().flatten().map(|d| d.ped).collect();
    ids.sort_unstable();
    ids.dedup();
    let mut crowd = Crowd::new(ids.len(), rec.frames.len());
    for (t, rows) in rec.detections.iter().enumerate() {
        for d in rows {
            if let Ok(a) = ids.binary_search(&d.ped) {
                crowd.set(a, t, Some(d.pos));
            }
        }
    }
    (crowd, ids)
}

/// The scene examples of one recording: for every step `c` and every
/// pedestrian seen at `c - H ..= c + 1`, its window ending at `c` and the joint
/// action over `c -> c + 1`. Steps across a gap in the frame numbers (frames
/// nobody was seen in) are left out, so every velocity spans one 0.4 s step.
pub fn scene_examples(scene: &PedestrianScene, rec: &Recording, out: &mut WindowedDataset) {
    let (crowd, _) = recording_crowd(rec);
    let h = HISTORY_STEPS;
    let mut window = vec![0.0f32; h * scene.state_dim()];
    let mut action = vec![0.0f32; scene.action_dim()];
    for c in h..rec.frames.len().saturating_sub(1) {
        if !(c - h + 1..=c + 1).all(|i| rec.step_is_regular(i)) {
            continue;
        }
        let candidates = crowd.candidates(c);
        for ego in 0..crowd.agents() {
            if crowd.get(ego, c + 1).is_none() {
                continue;
            }
            let Some(view) = scene.encode_window(&crowd, ego, c, &candidates, &mut window) else { continue };
            if scene.encode_action(&crowd, &view, &mut action).is_some() {
                out.push(&window, &action);
            }
        }
    }
}

/// The scene examples of several recordings.
pub fn scene_dataset(scene: &PedestrianScene, recordings: &[Recording]) -> WindowedDataset {
    let mut data = WindowedDataset::new(scene.state_dim(), scene.action_dim(), HISTORY_STEPS);
    for rec in recordings {
        scene_examples(scene, rec, &mut data);
    }
    data
}

/// What a prediction of `window` may see, as a crowd of [`OBS_STEPS`] steps:
/// the scored pedestrians first (agent `i` is `window.scored[i]`), then the context.
pub fn observed_crowd(window: &Window) -> Crowd {
    let agents = window.observation();
    let mut crowd = Crowd::new(agents.len(), OBS_STEPS);
    for (a, steps) in agents.iter().enumerate() {
        for (t, p) in steps.iter().enumerate() {
            crowd.set(a, t, *p);
        }
    }
    crowd
}

/// The whole crowd of `window` over its [`WINDOW_STEPS`] steps: the scored
/// pedestrians (agent `i` is `window.scored[i]`) at every step, then the
/// context pedestrians where they were seen in the observed steps.
pub fn window_crowd(window: &Window) -> Crowd {
    let mut crowd = Crowd::new(window.scored.len() + window.context.len(), WINDOW_STEPS);
    for (a, p) in window.scored.iter().enumerate() {
        for (t, q) in p.positions.iter().enumerate() {
            crowd.set(a, t, Some(*q));
        }
    }
    for (n, p) in window.context.iter().enumerate() {
        for (t, q) in p.observed.iter().enumerate() {
            crowd.set(window.scored.len() + n, t, *q);
        }
    }
    crowd
}

/// One scored pedestrian of a benchmark window as a state-level example of
/// its scene: the history window the model is given (from the observed steps
/// only) and the true continuation in the same layout, frame and slots.
#[derive(Debug, Clone, PartialEq)]
pub struct StateWindow {
    /// `HISTORY_STEPS x state_dim` states ending at the last observed step.
    pub history: Vec<f32>,
    /// `PRED_STEPS x state_dim` true states after it.
    pub future: Vec<f32>,
    /// Per neighbour slot: its neighbour is seen at the last observed step and
    /// at every future step (only then is its continuation a truth).
    pub slot_seen: Vec<bool>,
}

/// Every scored pedestrian of `window` as the ego of a [`StateWindow`].
pub fn state_windows(scene: &PedestrianScene, window: &Window) -> Vec<StateWindow> {
    let crowd = window_crowd(window);
    let c = OBS_STEPS - 1;
    let candidates = crowd.candidates(c);
    let sd = scene.state_dim();
    let mut out = Vec::with_capacity(window.scored.len());
    for ego in 0..window.scored.len() {
        let mut history = vec![0.0f32; HISTORY_STEPS * sd];
        let mut future = vec![0.0f32; PRED_STEPS * sd];
        let Some(view) = scene.encode_window(&crowd, ego, c, &candidates, &mut history) else { continue };
        if let Some(slot_seen) = scene.encode_continuation(&crowd, &view, PRED_STEPS, &mut future) {
            out.push(StateWindow { history, future, slot_seen });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use gantrack_core::systems::pedestrian::PedestrianSceneSettings;

    #[test]
    fn examples_need_a_full_window_and_a_regular_next_step() {
        // Two walkers over 12 frames; a gap in the frame numbers after frame index 9.
        let mut text = String::new();
        for f in 0..12i64 {
            let frame = if f >= 10 { f * 10 + 30 } else { f * 10 };
            text.push_str(&format!("{frame} 1 {} 0\n{frame} 2 {} 1\n", f as f64 * 0.5, f as f64 * 0.4));
        }
        let rec = Recording::parse("toy", &text, "toy").unwrap();
        let scene = PedestrianScene::from_settings(&PedestrianSceneSettings::default()).unwrap();
        let data = scene_dataset(&scene, std::slice::from_ref(&rec));
        // c = 7 and 8 (c + 1 <= 9: c = 9 would step across the gap), two egos each.
        assert_eq!(data.len(), 4);
        assert_eq!(data.history_len, HISTORY_STEPS);
        // The first example's ego walks at 1.25 m/s straight ahead.
        assert!((data.action(0)[0] - 1.25).abs() < 1e-5 && data.action(0)[1].abs() < 1e-5);
    }

    #[test]
    fn state_windows_see_the_observed_steps_and_continue_them() {
        // Two walkers side by side for 20 frames: each is the other's neighbour.
        let mut text = String::new();
        for f in 0..20i64 {
            text.push_str(&format!("{} 1 {} 0\n{} 2 {} 1\n", f * 10, f as f64 * 0.5, f * 10, f as f64 * 0.5));
        }
        let rec = Recording::parse("toy", &text, "toy").unwrap();
        let windows = crate::eth_ucy::benchmark_windows(std::slice::from_ref(&rec));
        assert_eq!(windows.len(), 1);
        let scene = PedestrianScene::from_settings(&PedestrianSceneSettings::default()).unwrap();
        let examples = state_windows(&scene, &windows[0]);
        assert_eq!(examples.len(), 2);
        let sd = scene.state_dim();
        for e in &examples {
            assert_eq!((e.history.len(), e.future.len()), (HISTORY_STEPS * sd, PRED_STEPS * sd));
            assert_eq!(e.slot_seen, vec![true, false, false, false]);
            // 1.25 m/s straight ahead in the ego frame, then and later; the neighbour 1 m to the side.
            for state in e.history.chunks(sd).chain(e.future.chunks(sd)) {
                assert!((state[0] - 1.25).abs() < 1e-5 && state[1].abs() < 1e-5, "{state:?}");
                assert!((state[3].abs() - 1.0).abs() < 1e-5 && state[6] == 1.0, "{state:?}");
            }
        }
    }
}
