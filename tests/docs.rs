//! The documentation against the code: every relative link of README.md and
//! docs/ resolves, and every `flowbound` command line they show names a
//! subcommand and flags that exist (checked against the binary's own help).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use crate::common::run;

/// README.md and every Markdown file under docs/.
fn documents() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut docs = vec![root.join("README.md")];
    let mut more: Vec<PathBuf> = std::fs::read_dir(root.join("docs"))
        .expect("docs/")
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "md"))
        .collect();
    more.sort();
    docs.extend(more);
    docs
}

/// The targets of the Markdown links `[text](target)` of `text`.
fn links(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(i) = rest.find("](") {
        rest = &rest[i + 2..];
        if let Some(end) = rest.find(')') {
            out.push(rest[..end].trim().to_string());
            rest = &rest[end..];
        }
    }
    out
}

/// The code of `text`: fenced blocks and inline spans.
fn code(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut fenced = false;
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        if fenced {
            out.push(line.to_string());
        } else {
            out.extend(line.split('`').skip(1).step_by(2).map(str::to_string));
        }
    }
    out
}

/// The `flowbound SUBCOMMAND ARGS…` command lines in a piece of code: each
/// as its words, cut at the shell's `|`, `&&`, `;`, `&` and `#`.
fn command_lines(code: &str) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    let before_comment = code.split('#').next().unwrap_or("");
    for part in before_comment.split(['|', ';', '&']) {
        let words: Vec<&str> = part.split_whitespace().collect();
        for (i, w) in words.iter().enumerate() {
            let program = w.rsplit('/').next().unwrap_or(w);
            let Some(sub) = words.get(i + 1) else {
                continue;
            };
            let is_word = sub.chars().all(|c| c.is_ascii_lowercase() || c == '-');
            if program == "flowbound" && is_word && !sub.starts_with('-') {
                out.push(words[i + 1..].iter().map(|s| s.to_string()).collect());
            }
        }
    }
    out
}

#[test]
fn every_relative_link_in_the_docs_resolves() {
    let mut broken = Vec::new();
    let mut checked = 0;
    for doc in documents() {
        let text = std::fs::read_to_string(&doc).unwrap();
        for target in links(&text) {
            let target = target.split_whitespace().next().unwrap_or("");
            if target.is_empty()
                || target.starts_with('#')
                || target.contains("://")
                || target.starts_with("mailto:")
            {
                continue;
            }
            let file = target.split('#').next().unwrap();
            checked += 1;
            if !doc.parent().unwrap().join(file).exists() {
                broken.push(format!("{}: {target}", doc.display()));
            }
        }
    }
    assert!(broken.is_empty(), "broken links:\n{}", broken.join("\n"));
    assert!(checked > 10, "only {checked} relative links found");
}

#[test]
fn every_flowbound_command_shown_in_the_docs_exists() {
    // Help text's flags by command path (`["remote", "limit"]`), or `None`
    // where there is no such command.
    let mut helps: BTreeMap<Vec<String>, Option<BTreeSet<String>>> = BTreeMap::new();
    let mut help_flags = |path: Vec<String>| -> Option<BTreeSet<String>> {
        helps
            .entry(path.clone())
            .or_insert_with(|| {
                let args: Vec<&str> = path.iter().map(String::as_str).chain(["--help"]).collect();
                let o = run(&args);
                o.status.success().then(|| {
                    String::from_utf8_lossy(&o.stdout)
                        .split(|c: char| c.is_whitespace() || c == ',' || c == '[' || c == ']')
                        .filter(|w| w.starts_with("--") && w.len() > 2)
                        .map(|w| w.split('=').next().unwrap().to_string())
                        .collect()
                })
            })
            .clone()
    };
    let mut wrong = Vec::new();
    let mut checked = 0;
    for doc in documents() {
        let text = std::fs::read_to_string(&doc).unwrap();
        for snippet in code(&text) {
            for line in command_lines(&snippet) {
                let sub = line[0].clone();
                checked += 1;
                let Some(mut known) = help_flags(vec![sub.clone()]) else {
                    wrong.push(format!(
                        "{}: no subcommand `flowbound {sub}`",
                        doc.display()
                    ));
                    continue;
                };
                // `flowbound stage NAME ARGS…` passes ARGS to the process.
                if sub == "stage" {
                    continue;
                }
                // Nested subcommands (`remote … limit`): their flags too.
                for w in line[1..]
                    .iter()
                    .filter(|w| w.chars().all(|c| c.is_ascii_lowercase()))
                {
                    known.extend(help_flags(vec![sub.clone(), w.clone()]).unwrap_or_default());
                }
                for flag in line[1..]
                    .iter()
                    .filter(|w| w.starts_with("--") && w.len() > 2)
                {
                    let flag = flag
                        .split('=')
                        .next()
                        .unwrap()
                        .trim_end_matches([',', '.', ')']);
                    if !known.contains(flag) {
                        wrong.push(format!(
                            "{}: `flowbound {sub}` has no {flag}",
                            doc.display()
                        ));
                    }
                }
            }
        }
    }
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
    assert!(checked > 10, "only {checked} command lines found");
}

/// The keys a section's struct accepts, as its `deny_unknown_fields` lists
/// them when handed a key it does not know.
fn struct_keys<T: serde::de::DeserializeOwned + Default>() -> BTreeSet<String> {
    let doc = flowbound_model::Document::parse("[t]\nno_such_key_ = 0\n", "probe.toml").unwrap();
    let Err(e) = doc.section::<T>("t") else {
        panic!("a struct that denies unknown keys");
    };
    let (_, expected) = e
        .problem
        .split_once("expected")
        .unwrap_or_else(|| panic!("{e}"));
    expected
        .split('`')
        .skip(1)
        .step_by(2)
        .map(str::to_string)
        .collect()
}

/// A wrapper giving a struct without `Default` one (only for the probe,
/// which fails before any field is needed).
struct Probe<T>(Option<T>);

impl<T> Default for Probe<T> {
    fn default() -> Self {
        Probe(None)
    }
}

impl<'de, T: serde::Deserialize<'de>> serde::Deserialize<'de> for Probe<T> {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        T::deserialize(d).map(|t| Probe(Some(t)))
    }
}

/// The keys docs/configuration.md's table documents, by table: the first
/// code span of a row is `table.key` (or `[[table]]`), the spans after it
/// in that cell are sibling keys; `<slew|lift|…>` and `<j>` are one joint.
fn documented_keys() -> BTreeMap<String, BTreeSet<String>> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(root.join("docs/configuration.md")).unwrap();
    let mut out: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for line in text
        .lines()
        .filter(|l| l.starts_with("| `") || l.starts_with("| [["))
    {
        let cell = line.split(" | ").next().unwrap().trim_start_matches("| ");
        let cell = cell.replace("\\|", "|");
        let mut table: Option<String> = cell
            .strip_prefix("`[[")
            .and_then(|c| c.split_once("]]`"))
            .map(|(t, _)| t.to_string());
        for span in cell.split('`').skip(1).step_by(2) {
            if span.starts_with("[[") {
                continue;
            }
            let span = match (span.find('<'), span.find('>')) {
                (Some(a), Some(b)) => format!("{}<j>{}", &span[..a], &span[b + 1..]),
                _ => span.to_string(),
            };
            let key = match (&table, span.rsplit_once('.')) {
                (None, Some((t, k))) => {
                    table = Some(t.to_string());
                    k.to_string()
                }
                (Some(t), Some((t2, k))) if t2.starts_with(t.as_str()) || t == t2 => {
                    table = Some(t2.to_string());
                    k.to_string()
                }
                (Some(_), Some(_)) => panic!("row mixes tables: {line}"),
                (Some(_), None) => span.clone(),
                (None, None) => panic!("a row's first key names its table: {line}"),
            };
            out.entry(table.clone().unwrap()).or_default().insert(key);
        }
    }
    out
}

#[test]
fn the_configuration_reference_documents_exactly_the_keys_of_each_section() {
    use flowbound_model::config as m;
    let structs: Vec<(&str, BTreeSet<String>)> = vec![
        ("control", struct_keys::<Probe<m::ControlConfig>>()),
        ("tool", struct_keys::<Probe<m::ToolConfig>>()),
        ("joints.<j>", struct_keys::<Probe<m::JointConfig>>()),
        ("joints.<j>.motor", struct_keys::<Probe<m::MotorConfig>>()),
        (
            "joints.<j>.cylinder",
            struct_keys::<Probe<m::CylinderConfig>>(),
        ),
        (
            "joints.<j>.sensor",
            struct_keys::<Probe<m::JointSensorConfig>>(),
        ),
        ("valves", struct_keys::<Probe<m::ValvesConfig>>()),
        ("pump", struct_keys::<Probe<m::PumpConfig>>()),
        ("pump.engine", struct_keys::<Probe<m::EngineConfig>>()),
        ("ik", struct_keys::<Probe<m::IkConfig>>()),
        (
            "valve_control",
            struct_keys::<Probe<m::ValveControlConfig>>(),
        ),
        ("sensors", struct_keys::<Probe<m::SensorsConfig>>()),
        ("plant", struct_keys::<Probe<m::PlantConfig>>()),
        ("plant.obstacle", struct_keys::<Probe<m::ObstacleConfig>>()),
        ("trajectory", struct_keys::<Probe<m::TrajectoryConfig>>()),
        ("scaling", struct_keys::<m::ScalingConfig>()),
        ("operator", struct_keys::<Probe<m::OperatorConfig>>()),
        ("operator.axes", struct_keys::<m::OperatorAxes>()),
        ("operator.axes.<j>", struct_keys::<m::AxisConfig>()),
        ("pump_share", struct_keys::<Probe<m::PumpShareConfig>>()),
        (
            "stack",
            struct_keys::<flowbound_runtime::config::StackConfig>(),
        ),
        (
            "stack.stage",
            struct_keys::<Probe<flowbound_runtime::config::ExtraStage>>(),
        ),
        ("udp", struct_keys::<flowbound_bridges::UdpConfig>()),
        ("can", struct_keys::<flowbound_bridges::CanConfig>()),
        (
            "zenoh",
            struct_keys::<flowbound_zenoh::config::ZenohConfig>(),
        ),
        (
            "record",
            struct_keys::<flowbound_record::config::RecordConfig>(),
        ),
    ];
    let docs = documented_keys();
    let tables: BTreeSet<&str> = structs.iter().map(|(t, _)| *t).collect();
    for (table, mut keys) in structs {
        // A field that is a documented table of its own (a joint's motor or
        // cylinder, `[[stack.stage]]`) is documented by that table's rows.
        keys.retain(|k| !tables.contains(format!("{table}.{k}").as_str()));
        let documented = docs.get(table).cloned().unwrap_or_default();
        assert_eq!(
            documented, keys,
            "docs/configuration.md against the struct of `[{table}]`"
        );
    }
    for table in docs.keys() {
        assert!(
            tables.contains(table.as_str()),
            "documented table `{table}` has no struct here"
        );
    }
    // Every top-level section is some crate's, and the reference covers them all.
    let top: BTreeSet<&str> = tables
        .iter()
        .map(|t| t.split('.').next().unwrap())
        .collect();
    let known: BTreeSet<&str> = flowbound::config::sections().into_iter().collect();
    assert_eq!(top, known);
}
