//! The machine as a Foxglove 3D scene, from forward kinematics of the
//! measured joint values: a pedestal up to the second joint and a box per
//! link between the joints' origins (whatever the chain: the X88's boom,
//! dipper and tool, an excavator's, a crane's telescope), the tool tip, the
//! reference path with the current reference point, and the tool tip's
//! trail; plus one `FrameTransform` per joint, named after it (base → slew →
//! lift → dipper → tilt → tcp on the X88), so Foxglove's transform tree
//! follows the machine too.
//!
//! Scenes are built at [`SCENE_PERIOD_TICKS`] (25 Hz at 1 kHz), far below the
//! control rate: a viewer needs no more, and a recording stays small.

use std::collections::VecDeque;
use std::fmt::Write as _;

use flowbound_messages::MAX_JOINTS;
use flowbound_model::chain::{Chain, JointKind};
use flowbound_model::config::Boom;
use glam::{DQuat, DVec3};

use crate::cycle::Cycle;
use crate::json::{write_f64, write_str, write_time};

/// Control ticks between two scenes (25 Hz at the 1 kHz default).
pub const SCENE_PERIOD_TICKS: u64 = 40;

/// Trail points kept: 10 s at 25 Hz.
const TRAIL_POINTS: usize = 250;

/// Builds scenes and transforms from cycles.
pub struct SceneBuilder {
    chain: Chain,
    joint_names: Vec<String>,
    /// The reference path as drawn: a polygon's corners, or a waypoint
    /// path sampled along its length.
    corners: Vec<DVec3>,
    /// Whether the reference is drawn as a loop.
    closed: bool,
    trail: VecDeque<DVec3>,
    next_tick: u64,
    /// Ticks between two scenes.
    period_ticks: u64,
}

/// Width of the link primitives, m.
const LINK_WIDTH_M: f64 = 0.12;

/// Points along `path` to draw it by: a polygon's corners (its edges are
/// straight), or 200 samples of a waypoint or joint path (its segments are
/// curves).
fn reference_points(path: &flowbound_model::trajectory::Path) -> Vec<DVec3> {
    match path {
        flowbound_model::trajectory::Path::Polygon(p) => p.corners().to_vec(),
        flowbound_model::trajectory::Path::Waypoints(_)
        | flowbound_model::trajectory::Path::Joints(_) => {
            let n = 200;
            (0..=n)
                .map(|i| path.sample(path.end_s() * i as f64 / n as f64).position)
                .collect()
        }
    }
}

impl SceneBuilder {
    /// A builder for `boom`'s geometry and path.
    pub fn new(boom: &Boom) -> Self {
        SceneBuilder {
            chain: boom.chain,
            joint_names: boom.joint_names.clone(),
            corners: reference_points(&boom.path),
            closed: boom.path.closed(),
            trail: VecDeque::with_capacity(TRAIL_POINTS),
            next_tick: 0,
            period_ticks: SCENE_PERIOD_TICKS,
        }
    }

    /// A scene every `ticks` ticks instead of [`SCENE_PERIOD_TICKS`] (a
    /// recording of the decisions writes its viewers' channels slower).
    pub fn set_period(&mut self, ticks: u64) {
        self.period_ticks = ticks.max(1);
    }

    /// Whether a scene is due at `cycle`; if so, the tool tip joins the trail.
    /// A missed tick does not skip a scene: the next cycle makes up for it.
    pub fn due(&mut self, cycle: &Cycle) -> bool {
        let tick = cycle.state.header.tick;
        if tick < self.next_tick {
            return false;
        }
        self.next_tick = tick - tick % self.period_ticks + self.period_ticks;
        if self.trail.len() == TRAIL_POINTS {
            self.trail.pop_front();
        }
        self.trail.push_back(DVec3::from_array(cycle.state.tcp));
        true
    }

    /// The chain's points in the world: each joint's origin, then the tip
    /// (at `chain.count`; the slots after it repeat the tip).
    fn points(&self, q: &[f64; MAX_JOINTS]) -> [DVec3; MAX_JOINTS + 1] {
        let (frames, tip) = self.chain.frames(q);
        let n = self.chain.count;
        std::array::from_fn(|i| if i < n { frames[i].origin } else { tip })
    }

    /// The `foxglove.SceneUpdate` JSON of `cycle` into `out`.
    pub fn scene_update(&self, cycle: &Cycle, out: &mut String) {
        out.clear();
        let t = cycle.state.header.published_ns;
        let p = self.points(&cycle.state.q);
        out.push_str("{\"deletions\":[],\"entities\":[");
        // The machine: the pedestal (the first joint's link, up to the
        // second joint), a box per later link, the tip.
        entity_open(out, t, "machine");
        out.push_str(",\"cubes\":[");
        let colors = [
            [0.95, 0.65, 0.1, 1.0],
            [0.95, 0.75, 0.2, 1.0],
            [0.35, 0.35, 0.4, 1.0],
        ];
        let n = self.chain.count;
        for i in 1..n {
            if i > 1 {
                out.push(',');
            }
            let k = i - 1;
            link_cube(
                out,
                p[i],
                p[i + 1],
                LINK_WIDTH_M * (1.4 - 0.2 * (k % 3) as f64),
                colors[k % colors.len()],
            );
        }
        out.push_str("],\"cylinders\":[");
        let h = p[1].z.max(0.05);
        out.push_str("{\"pose\":");
        pose(out, DVec3::new(0.0, 0.0, h / 2.0), DQuat::IDENTITY);
        out.push_str(",\"size\":");
        vec3(out, DVec3::new(0.6, 0.6, h));
        out.push_str(",\"bottom_scale\":1.0,\"top_scale\":0.8,\"color\":");
        color(out, [0.3, 0.3, 0.3, 1.0]);
        out.push_str("}],\"spheres\":[");
        sphere(out, p[n], 0.08, [0.9, 0.1, 0.1, 1.0]);
        out.push(',');
        sphere(
            out,
            DVec3::from_array(cycle.demand.tcp_ref),
            0.05,
            [0.1, 0.8, 0.2, 0.9],
        );
        out.push_str("],\"lines\":[]");
        entity_close(out);
        out.push(',');
        // The reference square.
        entity_open(out, t, "reference");
        out.push_str(",\"cubes\":[],\"cylinders\":[],\"spheres\":[],\"lines\":[");
        let kind = if self.closed { 1 } else { 0 };
        line(out, kind, &self.corners, [0.1, 0.8, 0.2, 1.0]);
        out.push(']');
        entity_close(out);
        out.push(',');
        // Where the tip has been.
        entity_open(out, t, "trail");
        out.push_str(",\"cubes\":[],\"cylinders\":[],\"spheres\":[],\"lines\":[");
        let trail: Vec<DVec3> = self.trail.iter().copied().collect();
        line(out, 0, &trail, [0.9, 0.2, 0.2, 1.0]);
        out.push(']');
        entity_close(out);
        if cycle.demand.operator_mode != 0 {
            // Operator mode: at the tip, what the stick demands (blue) and
            // what the flow bound let through (orange: × s_dot).
            let demanded = DVec3::from_array(cycle.demand.operator_velocity);
            let scaled = demanded * cycle.command.s_dot;
            out.push(',');
            entity_open_with_arrows(
                out,
                t,
                "operator",
                &[
                    (p[n], demanded, [0.2, 0.4, 1.0, 0.9]),
                    (p[n], scaled, [1.0, 0.5, 0.0, 1.0]),
                ],
            );
            out.push_str(",\"cubes\":[],\"cylinders\":[],\"spheres\":[],\"lines\":[]");
            entity_close(out);
        }
        out.push_str("]}");
    }

    /// The `foxglove.FrameTransforms` JSON of `cycle` into `out`: base →
    /// slew (about z) → boom (at the lift pivot, about x) → dipper → tool →
    /// tcp, each link along its frame's +y.
    pub fn frame_transforms(&self, cycle: &Cycle, out: &mut String) {
        out.clear();
        let t = cycle.state.header.published_ns;
        let frames = self.transforms(&cycle.state.q);
        out.push_str("{\"transforms\":[");
        let n = self.chain.count;
        for (i, (parent, child, tr, rot)) in frames.iter().take(n + 1).enumerate() {
            if i > 0 {
                out.push(',');
            }
            out.push_str("{\"timestamp\":");
            write_time(t, out);
            out.push_str(",\"parent_frame_id\":");
            write_str(parent, out);
            out.push_str(",\"child_frame_id\":");
            write_str(child, out);
            out.push_str(",\"translation\":");
            vec3(out, *tr);
            out.push_str(",\"rotation\":");
            quat(out, *rot);
            out.push('}');
        }
        out.push_str("]}");
    }

    /// Each joint's transform from its parent's frame at `q` (parent,
    /// child, translation, rotation), as URDF composes them: the joint's
    /// origin, then its motion; and the tool tip's on the last (at
    /// `chain.count`; the slots after it repeat it).
    fn transforms(&self, q: &[f64; MAX_JOINTS]) -> [(&str, &str, DVec3, DQuat); MAX_JOINTS + 1] {
        let n = self.chain.count;
        std::array::from_fn(|i| {
            if i >= n {
                let last = self.joint_names[n - 1].as_str();
                return (last, "tcp", self.chain.tool, DQuat::IDENTITY);
            }
            let joint = &self.chain.joints[i];
            let parent = if i == 0 {
                "base"
            } else {
                self.joint_names[i - 1].as_str()
            };
            let turn = DQuat::from_mat3(&joint.rotation);
            let (translation, rotation) = match joint.kind {
                JointKind::Revolute => (
                    joint.origin,
                    turn * DQuat::from_axis_angle(joint.axis, q[i]),
                ),
                JointKind::Prismatic => (joint.origin + joint.rotation * joint.axis * q[i], turn),
            };
            (parent, self.joint_names[i].as_str(), translation, rotation)
        })
    }

    /// The tool tip of `q` through the transform chain, for tests.
    pub fn tcp_through_frames(&self, q: &[f64; MAX_JOINTS]) -> DVec3 {
        let (mut at, mut turn) = (DVec3::ZERO, DQuat::IDENTITY);
        for (_, _, translation, rotation) in
            self.transforms(q).into_iter().take(self.chain.count + 1)
        {
            at += turn * translation;
            turn *= rotation;
        }
        at
    }
}

fn vec3(out: &mut String, v: DVec3) {
    out.push_str("{\"x\":");
    write_f64(v.x, out);
    out.push_str(",\"y\":");
    write_f64(v.y, out);
    out.push_str(",\"z\":");
    write_f64(v.z, out);
    out.push('}');
}

fn quat(out: &mut String, q: DQuat) {
    out.push_str("{\"x\":");
    write_f64(q.x, out);
    out.push_str(",\"y\":");
    write_f64(q.y, out);
    out.push_str(",\"z\":");
    write_f64(q.z, out);
    out.push_str(",\"w\":");
    write_f64(q.w, out);
    out.push('}');
}

fn pose(out: &mut String, position: DVec3, orientation: DQuat) {
    out.push_str("{\"position\":");
    vec3(out, position);
    out.push_str(",\"orientation\":");
    quat(out, orientation);
    out.push('}');
}

fn color(out: &mut String, c: [f64; 4]) {
    let _ = write!(
        out,
        "{{\"r\":{:?},\"g\":{:?},\"b\":{:?},\"a\":{:?}}}",
        c[0], c[1], c[2], c[3]
    );
}

fn entity_open(out: &mut String, t_ns: u64, id: &str) {
    entity_open_with_arrows(out, t_ns, id, &[]);
}

/// Seconds of motion an operator-mode velocity arrow is long: 0.3 m/s
/// draws 0.6 m.
const ARROW_S: f64 = 2.0;

/// [`entity_open`] with arrows: each from `at` along `v` (m/s, drawn
/// [`ARROW_S`] long), in its colour; a zero velocity draws nothing.
fn entity_open_with_arrows(
    out: &mut String,
    t_ns: u64,
    id: &str,
    arrows: &[(DVec3, DVec3, [f64; 4])],
) {
    out.push_str("{\"timestamp\":");
    write_time(t_ns, out);
    out.push_str(",\"frame_id\":\"base\",\"id\":");
    write_str(id, out);
    out.push_str(
        ",\"lifetime\":{\"sec\":0,\"nsec\":0},\"frame_locked\":false,\"metadata\":[],\"arrows\":[",
    );
    let mut first = true;
    for (at, v, c) in arrows {
        let len = v.length() * ARROW_S;
        if len < 1e-6 {
            continue;
        }
        if !first {
            out.push(',');
        }
        first = false;
        out.push_str("{\"pose\":");
        pose(
            out,
            *at,
            DQuat::from_rotation_arc(DVec3::X, *v / v.length()),
        );
        let head = (0.25 * len).min(0.15);
        let _ = write!(
            out,
            ",\"shaft_length\":{},\"shaft_diameter\":0.03,\"head_length\":{head},\"head_diameter\":0.08,\"color\":",
            (len - head).max(0.0)
        );
        color(out, *c);
        out.push('}');
    }
    out.push(']');
}

fn entity_close(out: &mut String) {
    out.push_str(",\"triangles\":[],\"texts\":[],\"models\":[]}");
}

/// A box from `a` to `b`, `width` square.
fn link_cube(out: &mut String, a: DVec3, b: DVec3, width: f64, c: [f64; 4]) {
    let d = b - a;
    let len = d.length();
    let rot = if len > 0.0 {
        DQuat::from_rotation_arc(DVec3::X, d / len)
    } else {
        DQuat::IDENTITY
    };
    out.push_str("{\"pose\":");
    pose(out, (a + b) / 2.0, rot);
    out.push_str(",\"size\":");
    vec3(out, DVec3::new(len, width, width));
    out.push_str(",\"color\":");
    color(out, c);
    out.push('}');
}

fn sphere(out: &mut String, at: DVec3, d: f64, c: [f64; 4]) {
    out.push_str("{\"pose\":");
    pose(out, at, DQuat::IDENTITY);
    out.push_str(",\"size\":");
    vec3(out, DVec3::splat(d));
    out.push_str(",\"color\":");
    color(out, c);
    out.push('}');
}

/// A line primitive: `kind` 0 strip, 1 loop (Foxglove's `LineType`).
fn line(out: &mut String, kind: u8, points: &[DVec3], c: [f64; 4]) {
    let _ = write!(out, "{{\"type\":{kind},\"pose\":");
    pose(out, DVec3::ZERO, DQuat::IDENTITY);
    out.push_str(",\"thickness\":0.02,\"scale_invariant\":false,\"points\":[");
    for (i, p) in points.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        vec3(out, *p);
    }
    out.push_str("],\"color\":");
    color(out, c);
    out.push_str(",\"colors\":[],\"indices\":[]}");
}

const NUM: &str = r#"{"type":"number"}"#;

fn object(title: &str, props: &[(&str, String)]) -> String {
    let mut s = format!(r#"{{"title":"{title}","type":"object","properties":{{"#);
    for (i, (k, v)) in props.iter().enumerate() {
        if i > 0 {
            s.push(',');
        }
        let _ = write!(s, "\"{k}\":{v}");
    }
    s.push_str("}}");
    s
}

fn array(items: String) -> String {
    format!(r#"{{"type":"array","items":{items}}}"#)
}

fn time_schema() -> String {
    object(
        "time",
        &[
            ("sec", r#"{"type":"integer","minimum":0}"#.into()),
            (
                "nsec",
                r#"{"type":"integer","minimum":0,"maximum":999999999}"#.into(),
            ),
        ],
    )
}

fn vec3_schema() -> String {
    object(
        "foxglove.Vector3",
        &[("x", NUM.into()), ("y", NUM.into()), ("z", NUM.into())],
    )
}

fn quat_schema() -> String {
    object(
        "foxglove.Quaternion",
        &[
            ("x", NUM.into()),
            ("y", NUM.into()),
            ("z", NUM.into()),
            ("w", NUM.into()),
        ],
    )
}

fn pose_schema() -> String {
    object(
        "foxglove.Pose",
        &[("position", vec3_schema()), ("orientation", quat_schema())],
    )
}

fn color_schema() -> String {
    object(
        "foxglove.Color",
        &[
            ("r", NUM.into()),
            ("g", NUM.into()),
            ("b", NUM.into()),
            ("a", NUM.into()),
        ],
    )
}

/// The JSON schema of `foxglove.SceneUpdate` (the parts this recorder writes).
pub fn scene_update_schema() -> String {
    let shaped = |title: &str| {
        object(
            title,
            &[
                ("pose", pose_schema()),
                ("size", vec3_schema()),
                ("color", color_schema()),
            ],
        )
    };
    let cylinder = object(
        "foxglove.CylinderPrimitive",
        &[
            ("pose", pose_schema()),
            ("size", vec3_schema()),
            ("bottom_scale", NUM.into()),
            ("top_scale", NUM.into()),
            ("color", color_schema()),
        ],
    );
    let line = object(
        "foxglove.LinePrimitive",
        &[
            (
                "type",
                r#"{"type":"integer","description":"0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"}"#
                    .into(),
            ),
            ("pose", pose_schema()),
            ("thickness", NUM.into()),
            ("scale_invariant", r#"{"type":"boolean"}"#.into()),
            ("points", array(vec3_schema())),
            ("color", color_schema()),
            ("colors", array(color_schema())),
            ("indices", array(r#"{"type":"integer","minimum":0}"#.into())),
        ],
    );
    let any = || array(r#"{"type":"object"}"#.into());
    let entity = object(
        "foxglove.SceneEntity",
        &[
            ("timestamp", time_schema()),
            ("frame_id", r#"{"type":"string"}"#.into()),
            ("id", r#"{"type":"string"}"#.into()),
            ("lifetime", time_schema()),
            ("frame_locked", r#"{"type":"boolean"}"#.into()),
            ("metadata", any()),
            ("arrows", any()),
            ("cubes", array(shaped("foxglove.CubePrimitive"))),
            ("spheres", array(shaped("foxglove.SpherePrimitive"))),
            ("cylinders", array(cylinder)),
            ("lines", array(line)),
            ("triangles", any()),
            ("texts", any()),
            ("models", any()),
        ],
    );
    object(
        "foxglove.SceneUpdate",
        &[("deletions", any()), ("entities", array(entity))],
    )
}

/// The JSON schema of `foxglove.FrameTransforms`.
pub fn frame_transforms_schema() -> String {
    let tf = object(
        "foxglove.FrameTransform",
        &[
            ("timestamp", time_schema()),
            ("parent_frame_id", r#"{"type":"string"}"#.into()),
            ("child_frame_id", r#"{"type":"string"}"#.into()),
            ("translation", vec3_schema()),
            ("rotation", quat_schema()),
        ],
    );
    object("foxglove.FrameTransforms", &[("transforms", array(tf))])
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowbound_model::config::Config;
    use serde_json::Value;

    fn cycle(q: [f64; MAX_JOINTS], tick: u64, boom: &Boom) -> Cycle {
        let mut c = Cycle::default();
        c.state.q = q;
        c.state.tcp = boom.chain.forward(&q).to_array();
        c.state.header.tick = tick;
        c.state.header.published_ns = 1_500_000_000 + tick * 1_000_000;
        c
    }

    #[test]
    fn operator_mode_draws_the_demand_and_the_scaled_velocity_at_the_tip() {
        let boom = Config::embedded_default().boom();
        let b = SceneBuilder::new(&boom);
        let q = flowbound_model::per_joint(&[0.3, 0.6, -1.1, -0.4], 0.0);
        let mut c = cycle(q, 7, &boom);
        c.demand.operator_mode = 1;
        c.demand.operator_velocity = [0.0, 0.3, 0.0];
        c.command.s_dot = 0.5;
        let mut out = String::new();
        b.scene_update(&c, &mut out);
        let v: Value = serde_json::from_str(&out).unwrap();
        let op = v["entities"]
            .as_array()
            .unwrap()
            .iter()
            .find(|e| e["id"] == "operator")
            .expect("an operator entity");
        let arrows = op["arrows"].as_array().unwrap();
        assert_eq!(arrows.len(), 2);
        let length =
            |a: &Value| a["shaft_length"].as_f64().unwrap() + a["head_length"].as_f64().unwrap();
        assert!((length(&arrows[0]) - 0.6).abs() < 1e-9, "0.3 m/s, 2 s long");
        assert!((length(&arrows[1]) - 0.3).abs() < 1e-9, "× s_dot");
        let at = &arrows[0]["pose"]["position"];
        let tip = boom.chain.forward(&q);
        assert!((at["x"].as_f64().unwrap() - tip.x).abs() < 1e-9);
        // Path mode: no such entity.
        c.demand.operator_mode = 0;
        b.scene_update(&c, &mut out);
        assert!(!out.contains("\"operator\""));
    }

    #[test]
    fn the_scene_tip_and_the_transform_chain_agree_with_forward_kinematics() {
        let boom = Config::embedded_default().boom();
        let b = SceneBuilder::new(&boom);
        let q = flowbound_model::per_joint(&[0.3, 0.6, -1.1, -0.4], 0.0);
        let fk = boom.chain.forward(&q);
        assert!((b.points(&q)[4] - fk).length() < 1e-12);
        assert!((b.tcp_through_frames(&q) - fk).length() < 1e-12);
    }

    #[test]
    fn scenes_are_valid_json_at_25_hz_with_the_parts_of_the_boom() {
        let boom = Config::embedded_default().boom();
        let mut b = SceneBuilder::new(&boom);
        let mut scenes = 0;
        let mut out = String::new();
        for tick in 0..1000 {
            // A gap (missed ticks) must not cost a scene.
            if (395..405).contains(&tick) {
                continue;
            }
            let c = cycle(boom.q_home, tick, &boom);
            if b.due(&c) {
                scenes += 1;
                b.scene_update(&c, &mut out);
                let v: Value = serde_json::from_str(&out).expect("scene JSON");
                let e = v["entities"].as_array().unwrap();
                assert_eq!(e.len(), 3);
                assert_eq!(e[0]["cubes"].as_array().unwrap().len(), 3);
                let ts = &e[0]["timestamp"];
                assert_eq!(
                    ts["sec"].as_u64().unwrap() * 1_000_000_000 + ts["nsec"].as_u64().unwrap(),
                    c.state.header.published_ns
                );
                b.frame_transforms(&c, &mut out);
                let v: Value = serde_json::from_str(&out).expect("tf JSON");
                assert_eq!(v["transforms"].as_array().unwrap().len(), 5);
            }
        }
        assert_eq!(scenes, 25);
        for s in [scene_update_schema(), frame_transforms_schema()] {
            let _: Value = serde_json::from_str(&s).expect("schema JSON");
        }
    }
}
