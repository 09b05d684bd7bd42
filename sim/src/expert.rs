//! The scripted expert: pushes the object around the obstacle on the side it picks at the
//! start (left or right, 50/50, so the demonstrations are bimodal), then to the goal.

use crate::env::State;
use crate::model::PUSHER_RADIUS;

/// Furthest the expert moves the pusher target from the pusher per control step (m).
const MAX_STEP: f64 = 0.035;
/// How far ahead of the contact point the target leads while pushing (m): sets the speed.
const PUSH_LEAD: f64 = 0.04;
/// Clearance kept from the object while walking around it (m).
const CLEARANCE: f64 = 0.04;

/// Which way around the obstacle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Side {
    /// Around the obstacle's left end (-x).
    Left,
    /// Around its right end (+x).
    Right,
}

impl Side {
    fn sign(self) -> f64 {
        match self {
            Side::Left => -1.0,
            Side::Right => 1.0,
        }
    }
}

/// The expert's state: the chosen side and the waypoint the object is being pushed to.
#[derive(Debug, Clone)]
pub struct Expert {
    side: Side,
    object_radius: f64,
    goal: [f64; 2],
    waypoint: usize,
}

impl Expert {
    /// An expert going around `side` to `goal`, for an object of `object_radius`.
    pub fn new(side: Side, object_radius: f64, goal: [f64; 2]) -> Self {
        Self { side, object_radius, goal, waypoint: 0 }
    }

    /// The side it goes around.
    pub fn side(&self) -> Side {
        self.side
    }

    /// The object's waypoints: beside the obstacle below it, beside it above it, the goal.
    fn waypoints(&self) -> [[f64; 2]; 3] {
        let s = self.side.sign();
        [[s * 0.27, -0.12], [s * 0.27, 0.06], self.goal]
    }

    /// The pusher target for the next control step.
    pub fn act(&mut self, state: &State) -> [f64; 2] {
        let p = [state[0], state[1]];
        let o = [state[2], state[3]];
        let wps = self.waypoints();
        while self.waypoint + 1 < wps.len() && dist(o, wps[self.waypoint]) < 0.04 {
            self.waypoint += 1;
        }
        let wp = wps[self.waypoint];
        let to_wp = sub(wp, o);
        if norm(to_wp) < 1e-3 {
            return p;
        }
        let d = scale(to_wp, 1.0 / norm(to_wp));
        let reach = self.object_radius + PUSHER_RADIUS;
        let rel = sub(p, o);
        let along = dot(rel, d);
        let lateral_vec = sub(rel, scale(d, along));
        let lateral = norm(lateral_vec);
        let target = if along < -0.7 * reach && lateral < 0.35 * self.object_radius {
            // Behind the object: push through its centre towards the waypoint.
            add(o, scale(d, -reach + PUSH_LEAD))
        } else {
            let approach = add(o, scale(d, -(reach + CLEARANCE)));
            if segment_distance(p, approach, o) < reach + 0.01 {
                // The straight way would hit the object: walk around it on the pusher's side.
                let n = if lateral > 1e-6 { scale(lateral_vec, 1.0 / lateral) } else { [-d[1], d[0]] };
                let around = add(scale(n, 1.0), scale(d, -0.6));
                add(o, scale(around, (reach + CLEARANCE) / norm(around)))
            } else {
                approach
            }
        };
        let step = sub(target, p);
        let len = norm(step);
        if len > MAX_STEP { add(p, scale(step, MAX_STEP / len)) } else { target }
    }
}

fn add(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] + b[0], a[1] + b[1]]
}
fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}
fn scale(a: [f64; 2], s: f64) -> [f64; 2] {
    [a[0] * s, a[1] * s]
}
fn dot(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}
fn norm(a: [f64; 2]) -> f64 {
    a[0].hypot(a[1])
}
fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    norm(sub(a, b))
}

/// Distance of point `c` from the segment `a`-`b`.
fn segment_distance(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    let ab = sub(b, a);
    let len2 = dot(ab, ab);
    let t = if len2 > 0.0 { (dot(sub(c, a), ab) / len2).clamp(0.0, 1.0) } else { 0.0 };
    dist(add(a, scale(ab, t)), c)
}
