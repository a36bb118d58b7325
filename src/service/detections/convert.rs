//! Conversions between the detection messages of [`pb`] and the protocol-free
//! types (both adapters go through here).

use super::people::{PersonAnswer, PersonDetection, WorldState};
use super::table::DetectionSceneView;
use super::{
    Detection, DetectionAnswer, DetectionFrame, DetectionPrediction, DetectionSceneSpec, LaneSpec, RoadState,
    VehicleAnswer,
};
use crate::service::pb;

/// Scene options.
pub fn spec(o: pb::DetectionSceneOptions) -> DetectionSceneSpec {
    let lanes = o.lanes.map(|l| LaneSpec { widths_m: l.widths_m, left_edge_d_m: l.left_edge_d_m }).unwrap_or_default();
    DetectionSceneSpec {
        model: o.model,
        lanes,
        of_interest: o.of_interest,
        leave_after_s: o.leave_after_s,
        position_std_m: o.position_std_m,
        speed_std_mps: o.speed_std_mps,
        max_agents: o.max_agents as usize,
        num_particles: o.num_particles as usize,
        max_components: o.max_components as usize,
        seed: o.seed,
    }
}

/// A frame and its forecast options.
pub fn frame(r: pb::PushDetectionsRequest) -> (String, DetectionFrame, DetectionPrediction) {
    let detections = r
        .detections
        .into_iter()
        .map(|d| Detection { id: d.id, s_m: d.s_m, d_m: d.d_m, speed_mps: d.speed_mps })
        .collect();
    let f = r.forecast.unwrap_or_default();
    let predict = DetectionPrediction {
        horizon: f.horizon as usize,
        num_samples: f.num_samples as usize,
        include_samples: f.include_samples,
        seed: f.seed,
    };
    let people = r.people.into_iter().map(|p| PersonDetection { id: p.id, x_m: p.x_m, y_m: p.y_m }).collect();
    (r.scene_id, DetectionFrame { timestamp: r.timestamp, detections, people }, predict)
}

/// Scene info.
pub fn info(v: DetectionSceneView) -> pb::DetectionSceneInfo {
    pb::DetectionSceneInfo { scene_id: v.id, model: v.model, frames: v.frames, particles: v.particles }
}

fn road(s: RoadState) -> pb::RoadState {
    pb::RoadState { s_m: s.s_m, d_m: s.d_m, speed_mps: s.speed_mps }
}

fn vehicle(a: VehicleAnswer) -> pb::VehicleAnswer {
    pb::VehicleAnswer {
        id: a.id,
        lane: a.lane.map_or(0, u32::from),
        tracking: a.tracking,
        state: Some(road(a.state)),
        neighbours: a
            .neighbours
            .into_iter()
            .map(|n| pb::NeighbourState {
                slot: n.slot.to_string(),
                id: n.id,
                present: n.present,
                state: Some(road(n.state)),
            })
            .collect(),
        remaps: a.remaps,
        forecast: a.forecast.map(|f| pb::VehicleForecast {
            times: f.times,
            num_samples: f.num_samples as u32,
            cars: f
                .cars
                .into_iter()
                .map(|c| pb::CarForecast {
                    id: c.id,
                    s_p05_m: c.band_s_m.iter().map(|b| b[0]).collect(),
                    s_p95_m: c.band_s_m.iter().map(|b| b[1]).collect(),
                    d_p05_m: c.band_d_m.iter().map(|b| b[0]).collect(),
                    d_p95_m: c.band_d_m.iter().map(|b| b[1]).collect(),
                    mean_s_m: c.mean_s_m,
                    mean_d_m: c.mean_d_m,
                    samples: c.samples,
                })
                .collect(),
        }),
    }
}

fn world(s: WorldState) -> pb::WorldState {
    pb::WorldState { x_m: s.x_m, y_m: s.y_m, vx_mps: s.vx_mps, vy_mps: s.vy_mps }
}

fn person(a: PersonAnswer) -> pb::PersonAnswer {
    pb::PersonAnswer {
        id: a.id,
        tracking: a.tracking,
        state: Some(world(a.state)),
        neighbours: a
            .neighbours
            .into_iter()
            .map(|n| pb::PersonNeighbour {
                slot: n.slot as u32,
                id: n.id,
                present: n.present,
                state: Some(world(n.state)),
            })
            .collect(),
        remaps: a.remaps,
        forecast: a.forecast.map(|f| pb::PersonForecast {
            times: f.times,
            num_samples: f.num_samples as u32,
            people: f
                .people
                .into_iter()
                .map(|c| pb::PathForecast {
                    id: c.id,
                    x_p05_m: c.band_x_m.iter().map(|b| b[0]).collect(),
                    x_p95_m: c.band_x_m.iter().map(|b| b[1]).collect(),
                    y_p05_m: c.band_y_m.iter().map(|b| b[0]).collect(),
                    y_p95_m: c.band_y_m.iter().map(|b| b[1]).collect(),
                    mean_x_m: c.mean_x_m,
                    mean_y_m: c.mean_y_m,
                    samples: c.samples,
                })
                .collect(),
        }),
    }
}

/// The answer to a frame.
pub fn answer(scene_id: String, a: DetectionAnswer) -> pb::PushDetectionsResponse {
    pb::PushDetectionsResponse {
        scene_id,
        grid_time: a.grid_time,
        steps_processed: a.steps_processed as u32,
        vehicles: a.vehicles as u32,
        left: a.left,
        answers: a.answers.into_iter().map(vehicle).collect(),
        people: a.people.into_iter().map(person).collect(),
    }
}
