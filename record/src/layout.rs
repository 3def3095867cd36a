//! The Foxglove layout of a run: `docs/foxglove-layout.json` (written for
//! the X88) with the machine's own joint names on its per-joint plot, so a
//! run of any machine opens with its joints labelled. `launch` writes it
//! into the run folder (`foxglove-layout.json`).

use serde_json::Value;

/// The shipped layout, the template.
pub const TEMPLATE: &str = include_str!("../../docs/foxglove-layout.json");

/// The run folder's layout file.
pub const FILE: &str = "foxglove-layout.json";

/// The layout for a machine whose joints are `joint_names` (in order):
/// the per-joint plot gets one path per joint, `…_<k>_lpm` labelled with
/// joint `k`'s name (the template's first path the pattern for the others),
/// and any other per-joint path is labelled too. Pretty JSON.
pub fn for_machine(joint_names: &[String]) -> String {
    let mut layout: Value = serde_json::from_str(TEMPLATE).expect("the shipped layout is JSON");
    if let Some(paths) = layout["configById"]["Plot!joints"]["paths"].as_array_mut()
        && let Some(first) = paths.first().cloned()
    {
        let pattern = first["value"].as_str().unwrap_or_default().to_string();
        *paths = (1..=joint_names.len())
            .map(|k| {
                let mut path = first.clone();
                path["value"] = Value::String(pattern.replacen("_1_lpm", &format!("_{k}_lpm"), 1));
                path
            })
            .collect();
    }
    for config in layout["configById"]
        .as_object_mut()
        .into_iter()
        .flat_map(|m| m.values_mut())
    {
        let paths = config.get_mut("paths").and_then(Value::as_array_mut);
        for path in paths.into_iter().flatten() {
            let Some(joint) = path["value"].as_str().and_then(joint_of) else {
                continue;
            };
            if let Some(name) = joint_names.get(joint) {
                path["label"] = Value::String(name.clone());
            }
        }
    }
    serde_json::to_string_pretty(&layout).expect("JSON serializes")
}

/// The labels of a layout's per-joint plot, in order (empty if it has
/// none, or `layout` is not JSON): what a run's layout file says its joints
/// are.
pub fn joint_labels(layout: &str) -> Vec<String> {
    let Ok(layout) = serde_json::from_str::<Value>(layout) else {
        return Vec::new();
    };
    let paths = layout["configById"]["Plot!joints"]["paths"].as_array();
    paths
        .into_iter()
        .flatten()
        .filter_map(|p| p["label"].as_str().map(str::to_string))
        .collect()
}

/// The joint (0-based) a per-joint field such as
/// `/flow_diagnostics.flow_cmd_3_lpm` is of.
fn joint_of(path: &str) -> Option<usize> {
    let stem = path.strip_suffix("_lpm")?;
    let (_, k) = stem.rsplit_once('_')?;
    k.parse::<usize>().ok()?.checked_sub(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_per_joint_plot_takes_the_machines_names_and_nothing_else_changes() {
        let names: Vec<String> = ["swing", "boom", "stick", "bucket"]
            .map(String::from)
            .into();
        let template: Value = serde_json::from_str(TEMPLATE).unwrap();
        assert_eq!(joint_labels(&for_machine(&names)), names);
        // The X88's names give the template back.
        let x88: Vec<String> = ["slew", "lift", "dipper", "tilt"].map(String::from).into();
        let same: Value = serde_json::from_str(&for_machine(&x88)).unwrap();
        assert_eq!(same, template);
        assert_eq!(joint_of("/flow_diagnostics.flow_cmd_3_lpm"), Some(2));
        // Three joints, eight: one path each, in order.
        for n in [3, 8] {
            let names: Vec<String> = (0..n).map(|k| format!("j{k}")).collect();
            let layout = for_machine(&names);
            assert_eq!(joint_labels(&layout), names);
            let v: Value = serde_json::from_str(&layout).unwrap();
            let last = &v["configById"]["Plot!joints"]["paths"][n - 1]["value"];
            assert_eq!(last, &format!("/flow_diagnostics.flow_cmd_{n}_lpm"));
        }
        assert_eq!(joint_of("/flow_diagnostics.flow_cmd_total_lpm"), None);
    }
}
