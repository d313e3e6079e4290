//! The privileged expert: knows the target's pose and velocity and the walls,
//! and emits the waypoints (SPEC §1.9) a trained model should learn: keep
//! ~2 m behind the target, facing it.
//!
//! With a clear straight corridor to the target it heads for the point 2 m
//! short of the target's predicted position (constant velocity) at each
//! waypoint time; with a wall in between it walks the target's own trail
//! (every position the target had, which is walkable by construction) up to
//! 1.5 m behind the target. Speeds are capped below the robot's limits.

use super::episode::{Sim, ROBOT_RADIUS};
use super::world::{dist, World};
use crate::control::{wrap_angle, Pose2};

/// Distance the expert keeps to the target, metres.
pub const FOLLOW_DIST: f32 = 1.7;

/// Longest dead reckoning of an unseen target ([`Expert::anticipate`]), seconds.
pub const ANTICIPATE_S: f32 = 3.0;

/// The expert's state: the target's trail and the robot's progress along it.
#[derive(Debug, Clone)]
pub struct Expert {
    pub follow: f32,
    /// Cruise speed cap, m/s.
    pub v_cap: f32,
    /// Backward speed cap, m/s.
    pub v_back: f32,
    /// Camera-limited: plan towards where the target was last *seen*, with
    /// a velocity estimated from its seen positions, not its true pose: the
    /// labels a frame-reading student can predict (a diagnostic teacher).
    pub camera_only: bool,
    /// Extrapolate the target's motion over the plan (its velocity); off, the
    /// plan heads for where the target is (was last seen) now: a purely reactive teacher.
    pub predict: bool,
    /// Camera-limited: while the target is out of sight, assume it kept the
    /// velocity it had when last seen (for at most [`ANTICIPATE_S`], never
    /// through a wall): what the history frames show of where it was going.
    pub anticipate: bool,
    trail: Vec<[f32; 2]>,
    /// Arc length (m) at each trail point.
    arc: Vec<f32>,
    progress: usize,
    /// (step, position) of the target's last sightings, newest last.
    seen: Vec<(usize, [f32; 2])>,
}

impl Default for Expert {
    fn default() -> Self {
        Self {
            follow: FOLLOW_DIST,
            v_cap: 2.0,
            v_back: 0.5,
            camera_only: false,
            predict: true,
            anticipate: false,
            trail: Vec::new(),
            arc: Vec::new(),
            progress: 0,
            seen: Vec::new(),
        }
    }
}

impl Expert {
    /// The camera-limited expert ([`Expert::camera_only`]).
    pub fn camera() -> Self {
        Self {
            camera_only: true,
            ..Self::default()
        }
    }

    /// The camera-limited expert without extrapolation ([`Expert::predict`] off).
    pub fn reactive() -> Self {
        Self {
            predict: false,
            ..Self::camera()
        }
    }

    /// The reactive expert that dead-reckons an unseen target ([`Expert::anticipate`]).
    pub fn anticipating() -> Self {
        Self {
            anticipate: true,
            ..Self::reactive()
        }
    }

    /// Forgets the trail (new episode).
    pub fn reset(&mut self) {
        self.trail.clear();
        self.arc.clear();
        self.progress = 0;
        self.seen.clear();
    }

    /// The camera-limited expert's view of the target: its last sighting, the
    /// velocity to plan with (the mean over the sightings of the 0.5 s before
    /// the last one; zero once that is 0.5 s old), the seconds since the last
    /// sighting, and that mean velocity however old it is (for dead reckoning).
    fn sighted(&mut self, sim: &Sim) -> ([f32; 2], [f32; 2], f32, [f32; 2]) {
        let t = sim.target();
        if sim.faces(0) && dist([sim.robot.x, sim.robot.y], t.pos) < 8.0 {
            self.seen.push((sim.step, t.pos));
        }
        let Some(&(last_step, last)) = self.seen.last() else {
            return (t.pos, [0.0; 2], 0.0, [0.0; 2]);
        };
        let window = (0.5 / sim.cfg.step_dt).round().max(1.0) as usize;
        let first = self
            .seen
            .iter()
            .find(|(s, _)| last_step - s <= window)
            .copied()
            .unwrap_or((last_step, last));
        let span = (last_step - first.0) as f32 * sim.cfg.step_dt;
        let stale = sim.step.saturating_sub(last_step) as f32 * sim.cfg.step_dt;
        let seen_vel = if span > 0.0 {
            [(last[0] - first.1[0]) / span, (last[1] - first.1[1]) / span]
        } else {
            [0.0; 2]
        };
        let vel = if stale < 0.5 { seen_vel } else { [0.0; 2] };
        (last, vel, stale, seen_vel)
    }

    /// Where an unseen target would be had it kept `vel` for `stale` seconds
    /// after its last sighting `last` (at most [`ANTICIPATE_S`]), stopped
    /// short of the first wall on the way.
    fn dead_reckon(world: &World, last: [f32; 2], vel: [f32; 2], stale: f32) -> [f32; 2] {
        let h = stale.min(ANTICIPATE_S);
        let mut p = last;
        let n = (h / 0.1).ceil() as usize;
        for i in 1..=n {
            let tk = (i as f32 * 0.1).min(h);
            let q = [last[0] + vel[0] * tk, last[1] + vel[1] * tk];
            if !world.circle_free(q, 0.2) || !world.line_of_sight(last, q) {
                break;
            }
            p = q;
        }
        p
    }

    fn push_trail(&mut self, p: [f32; 2]) {
        match self.trail.last() {
            Some(&last) if dist(last, p) < 0.1 => {}
            Some(&last) => {
                let s = self.arc.last().copied().unwrap_or(0.0) + dist(last, p);
                self.trail.push(p);
                self.arc.push(s);
            }
            None => {
                self.trail.push(p);
                self.arc.push(0.0);
            }
        }
    }

    /// Waypoints for the current state of `sim`.
    pub fn act(&mut self, sim: &Sim) -> Vec<[f32; 3]> {
        let robot = sim.robot;
        let r = [robot.x, robot.y];
        if self.trail.is_empty() {
            self.push_trail(r);
        }
        let (pos, mut vel) = if self.camera_only {
            let (last, vel, stale, seen_vel) = self.sighted(sim);
            if self.anticipate && stale > 0.0 {
                (
                    Self::dead_reckon(&sim.spec.world, last, seen_vel, stale),
                    vel,
                )
            } else {
                (last, vel)
            }
        } else {
            (sim.target().pos, sim.target().vel)
        };
        if !self.predict {
            vel = [0.0; 2];
        }
        self.push_trail(pos);
        let world = &sim.spec.world;
        let n = sim.cfg.num_waypoints;
        let dt = sim.cfg.waypoint_dt;
        let wps = if world.segment_clear(r, pos, ROBOT_RADIUS + 0.1) {
            self.direct(world, robot, pos, vel, n, dt)
        } else if dist(r, pos) < 1.5 {
            // Too close with a corner in between: give way.
            self.back_off(world, robot, pos, n, dt)
        } else if let Some(path) = world.path_with_clearance(r, pos, ROBOT_RADIUS + 0.03) {
            self.along_path(world, robot, &path, pos, n, dt)
        } else {
            self.along_trail(world, robot, pos, n, dt)
        };
        let others: Vec<([f32; 2], [f32; 2])> =
            sim.people[1..].iter().map(|p| (p.pos, p.vel)).collect();
        avoid(world, robot, pos, wps, &others, dt)
    }

    fn direct(
        &mut self,
        world: &World,
        robot: Pose2,
        target: [f32; 2],
        vel: [f32; 2],
        n: usize,
        dt: f32,
    ) -> Vec<[f32; 3]> {
        let mut w = [robot.x, robot.y];
        let mut out = Vec::with_capacity(n);
        for k in 1..=n {
            let tk = k as f32 * dt;
            let mut pt = [target[0] + vel[0] * tk, target[1] + vel[1] * tk];
            if !world.line_of_sight(target, pt) {
                pt = target;
            }
            let d = dist(w, pt).max(1e-3);
            let u = [(pt[0] - w[0]) / d, (pt[1] - w[1]) / d];
            let goal = [pt[0] - u[0] * self.follow, pt[1] - u[1] * self.follow];
            let mut step = [goal[0] - w[0], goal[1] - w[1]];
            let len = (step[0] * step[0] + step[1] * step[1]).sqrt();
            let cap = if d < self.follow {
                self.v_back * dt
            } else {
                self.v_cap * dt
            };
            if len > cap {
                step = [step[0] * cap / len, step[1] * cap / len];
            }
            let next = [w[0] + step[0], w[1] + step[1]];
            if world.circle_free(next, ROBOT_RADIUS) {
                w = next;
            }
            let yaw = (pt[1] - w[1]).atan2(pt[0] - w[0]);
            out.push(local(robot, w, yaw));
        }
        out
    }

    fn back_off(
        &self,
        world: &World,
        robot: Pose2,
        target: [f32; 2],
        n: usize,
        dt: f32,
    ) -> Vec<[f32; 3]> {
        let r = [robot.x, robot.y];
        let d = dist(r, target).max(1e-3);
        let away = [(r[0] - target[0]) / d, (r[1] - target[1]) / d];
        let mut w = r;
        (1..=n)
            .map(|_| {
                let next = [
                    w[0] + away[0] * self.v_back * dt,
                    w[1] + away[1] * self.v_back * dt,
                ];
                if world.circle_free(next, ROBOT_RADIUS) {
                    w = next;
                }
                local(robot, w, (target[1] - w[1]).atan2(target[0] - w[0]))
            })
            .collect()
    }

    /// Walks a planned path towards the target, stopping 1.5 m short along it.
    fn along_path(
        &self,
        world: &World,
        robot: Pose2,
        path: &[[f32; 2]],
        target: [f32; 2],
        n: usize,
        dt: f32,
    ) -> Vec<[f32; 3]> {
        let len = super::world::path_length(path);
        let s_end = (len - self.follow * 0.75).max(0.0);
        let mut prev = [robot.x, robot.y];
        (1..=n)
            .map(|k| {
                let s = (self.v_cap * k as f32 * dt).min(s_end);
                let p = super::episode::point_at(path, s);
                let yaw = if world.line_of_sight(p, target) {
                    (target[1] - p[1]).atan2(target[0] - p[0])
                } else if dist(prev, p) > 1e-3 {
                    (p[1] - prev[1]).atan2(p[0] - prev[0])
                } else {
                    robot.yaw
                };
                prev = p;
                local(robot, p, yaw)
            })
            .collect()
    }

    fn along_trail(
        &mut self,
        world: &World,
        robot: Pose2,
        target: [f32; 2],
        n: usize,
        dt: f32,
    ) -> Vec<[f32; 3]> {
        let r = [robot.x, robot.y];
        // Progress: the farthest trail point reachable in a straight line,
        // searched ahead of the previous progress.
        let start = self.progress.min(self.trail.len() - 1);
        let mut best = start;
        for i in start..self.trail.len() {
            if dist(r, self.trail[i]) < 6.0 && world.segment_clear(r, self.trail[i], ROBOT_RADIUS) {
                best = i;
            }
        }
        self.progress = best;
        let s_end = self.arc.last().copied().unwrap_or(0.0) - self.follow * 0.75;
        let s0 = self.arc[best] - dist(r, self.trail[best]);
        let mut out = Vec::with_capacity(n);
        let mut prev = r;
        for k in 1..=n {
            let s = (s0 + self.v_cap * k as f32 * dt).min(s_end.max(s0));
            let p = if s < self.arc[best] {
                // Still on the way to the first visible trail point.
                let d = dist(r, self.trail[best]).max(1e-3);
                let f = ((s - s0) / d).clamp(0.0, 1.0);
                [
                    r[0] + (self.trail[best][0] - r[0]) * f,
                    r[1] + (self.trail[best][1] - r[1]) * f,
                ]
            } else {
                self.point_at(s)
            };
            let yaw = if world.line_of_sight(p, target) {
                (target[1] - p[1]).atan2(target[0] - p[0])
            } else if dist(prev, p) > 1e-3 {
                (p[1] - prev[1]).atan2(p[0] - prev[0])
            } else {
                robot.yaw
            };
            out.push(local(robot, p, yaw));
            prev = p;
        }
        out
    }

    fn point_at(&self, s: f32) -> [f32; 2] {
        let i = self.arc.partition_point(|&a| a <= s);
        if i == 0 {
            return self.trail[0];
        }
        if i >= self.trail.len() {
            return self.trail[self.trail.len() - 1];
        }
        let (a, b) = (self.trail[i - 1], self.trail[i]);
        let (sa, sb) = (self.arc[i - 1], self.arc[i]);
        let f = ((s - sa) / (sb - sa).max(1e-6)).clamp(0.0, 1.0);
        [a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f]
    }
}

/// A world point and yaw as a body-frame waypoint of `robot`.
fn local(robot: Pose2, p: [f32; 2], yaw: f32) -> [f32; 3] {
    let l = robot.to_local(p);
    [l[0], l[1], wrap_angle(yaw - robot.yaw)]
}

/// Pushes waypoints away from other people's predicted positions (constant
/// velocity), so the robot gives way to passers-by.
fn avoid(
    world: &World,
    robot: Pose2,
    target: [f32; 2],
    mut wps: Vec<[f32; 3]>,
    others: &[([f32; 2], [f32; 2])],
    dt: f32,
) -> Vec<[f32; 3]> {
    const RANGE: f32 = 1.2;
    let d = dist([robot.x, robot.y], target).max(1e-3);
    let u = [(target[0] - robot.x) / d, (target[1] - robot.y) / d];
    for (k, w) in wps.iter_mut().enumerate() {
        let t = (k + 1) as f32 * dt;
        let mut p = robot.to_world([w[0], w[1]]);
        for &(q, v) in others {
            let q = [q[0] + v[0] * t, q[1] + v[1] * t];
            let rel = [p[0] - q[0], p[1] - q[1]];
            let r = (rel[0] * rel[0] + rel[1] * rel[1]).sqrt().max(1e-3);
            if r < RANGE {
                let f = (RANGE - r) / r;
                let mut push = [rel[0] * f, rel[1] * f];
                // Mostly sidestep: keep only a little of a push away from the target.
                let along = push[0] * u[0] + push[1] * u[1];
                if along < 0.0 {
                    push = [push[0] - 0.7 * along * u[0], push[1] - 0.7 * along * u[1]];
                }
                p = [p[0] + push[0], p[1] + push[1]];
            }
        }
        if world.circle_free(p, ROBOT_RADIUS) {
            let l = robot.to_local(p);
            w[0] = l[0];
            w[1] = l[1];
        }
    }
    wps
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// Dead reckoning goes as far as the last seen velocity carries the
    /// target in the time since, at most [`ANTICIPATE_S`], and never through
    /// or into a wall.
    #[test]
    fn dead_reckoning_is_capped_and_stops_at_walls() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let world = World::generate(&mut rng);
        let (mut walled, mut free) = (0, 0);
        for i in 0..200 {
            let last = world.random_walkable(&mut rng);
            let a = i as f32 * 0.7;
            let vel = [a.cos() * 1.2, a.sin() * 1.2];
            for stale in [0.5f32, 2.0, 10.0] {
                let p = Expert::dead_reckon(&world, last, vel, stale);
                let d = dist(last, p);
                let reach = 1.2 * stale.min(ANTICIPATE_S);
                assert!(d <= reach + 1e-3, "went {d} m, at most {reach}");
                assert!(world.line_of_sight(last, p), "through a wall");
                if d > 0.0 {
                    assert!(world.circle_free(p, 0.2), "into a wall");
                }
                if stale == 10.0 {
                    if d < reach - 0.2 {
                        walled += 1;
                    } else {
                        free += 1;
                    }
                }
            }
        }
        // Both cases occur in a generated world.
        assert!(walled > 0 && free > 0, "walled {walled}, free {free}");
    }
}
