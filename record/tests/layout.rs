//! The Foxglove layout shipped in `docs/` plots only what a recording has:
//! every message path it names is a recorded topic and a field of that
//! topic's schema.

use flowbound_record::channels::channels;
use serde_json::Value;

fn paths(v: &Value, out: &mut Vec<String>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                match (k.as_str(), x) {
                    ("value" | "topicPath" | "topicToRender", Value::String(s)) => {
                        out.push(s.clone())
                    }
                    _ => paths(x, out),
                }
            }
        }
        Value::Array(a) => a.iter().for_each(|x| paths(x, out)),
        _ => {}
    }
}

#[test]
fn every_path_of_the_layout_is_a_recorded_field() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../docs/foxglove-layout.json"
    ))
    .unwrap();
    let layout: Value = serde_json::from_str(&text).unwrap();
    let mut found = Vec::new();
    paths(&layout["configById"], &mut found);
    assert!(found.len() >= 15, "{found:?}");
    let chans = channels();
    for p in &found {
        let (topic, field) = match p[1..].find('.') {
            Some(i) => (&p[..i + 1], Some(&p[i + 2..])),
            None => (p.as_str(), None),
        };
        let ch = chans
            .iter()
            .find(|c| c.topic == topic)
            .unwrap_or_else(|| panic!("{p}: no channel {topic}"));
        if let Some(field) = field {
            let name = field.split(['[', '.']).next().unwrap();
            let schema: Value = serde_json::from_str(&ch.schema).unwrap();
            assert!(
                schema["properties"].get(name).is_some(),
                "{p}: {topic} has no field {name}"
            );
        }
    }
    // The 3D panel shows the scene.
    assert_eq!(
        layout["configById"]["3D!boom"]["topics"]["/boom"]["visible"],
        true
    );
}
