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
/// every plotted path `…_<k>_lpm` of the per-joint plot labelled with joint
/// `k`'s name. Pretty JSON.
pub fn for_machine(joint_names: &[String]) -> String {
    let mut layout: Value = serde_json::from_str(TEMPLATE).expect("the shipped layout is JSON");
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
        assert_eq!(joint_of("/flow_diagnostics.flow_cmd_total_lpm"), None);
    }
}
