//! The configuration file as a document of sections, each owned by the
//! crate that uses it.
//!
//! One file configures a run, but no crate reads all of it: `model` takes the
//! machine and the algorithms' parameters ([`crate::Config`]), the runtime
//! takes `[stack]`, the bridges `[udp]` and `[can]`, the Zenoh bridge
//! `[zenoh]`. Each parses its section from the same [`Document`] with
//! [`Document::take`] and checks it with its own [`Section::validate`]; an
//! application that assembles the crates lists every section it knows and
//! calls [`Document::deny_unknown_sections`], so a misspelt section is an
//! error as a misspelt key is.
//!
//! Every error is a [`ConfigError`] naming the file, the dotted key, its line
//! (where it can be located) and the problem.

use serde::de::{DeserializeOwned, DeserializeSeed, IgnoredAny, MapAccess, Visitor};
use std::fmt;
use std::marker::PhantomData;
use std::path::Path;

/// A configuration error: which file, which key, where, and what is wrong.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    /// The file the configuration came from.
    pub file: String,
    /// Dotted key path, e.g. `joints.lift.cylinder.rod_mm` (empty for syntax errors).
    pub key: String,
    /// 1-based line of the key, where it could be located.
    pub line: Option<usize>,
    /// What is wrong.
    pub problem: String,
}

impl ConfigError {
    /// An error at `key` of `file`, its line not yet located.
    pub fn new(file: &str, key: impl Into<String>, problem: impl Into<String>) -> Self {
        ConfigError {
            file: file.to_string(),
            key: key.into(),
            line: None,
            problem: problem.into(),
        }
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "invalid configuration {}", self.file)?;
        if let Some(line) = self.line {
            write!(f, ":{line}")?;
        }
        if !self.key.is_empty() {
            write!(f, ": key `{}`", self.key)?;
        }
        write!(f, ": {}", self.problem)
    }
}

impl std::error::Error for ConfigError {}

/// A section of the file that a crate owns: its name and its own checks.
pub trait Section: DeserializeOwned + Default {
    /// Its name in the file (`[NAME]`).
    const NAME: &'static str;

    /// Checks every value; the first problem found is returned, its key
    /// dotted from the section's name.
    fn validate(&self, file: &str) -> Result<(), ConfigError>;
}

/// A configuration file, checked for TOML syntax, from which each crate
/// takes its own sections.
#[derive(Debug, Clone, PartialEq)]
pub struct Document {
    file: String,
    text: String,
    sections: Vec<String>,
}

impl Document {
    /// Parses `text`; `file` names it in errors.
    pub fn parse(text: &str, file: &str) -> Result<Document, ConfigError> {
        let table: toml::Table = text.parse().map_err(|e: toml::de::Error| ConfigError {
            line: e.span().map(|s| line_of(text, s.start)),
            ..ConfigError::new(file, "", e.message())
        })?;
        Ok(Document {
            file: file.to_string(),
            text: text.to_string(),
            sections: table.keys().cloned().collect(),
        })
    }

    /// Reads and parses the file at `path`.
    pub fn read(path: &Path) -> Result<Document, ConfigError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigError::new(&name, "", format!("cannot read the file: {e}")))?;
        Document::parse(&text, &name)
    }

    /// The name errors give the file.
    pub fn file(&self) -> &str {
        &self.file
    }

    /// The file's text.
    pub fn text(&self) -> &str {
        &self.text
    }

    /// The top-level sections the file has (in name order).
    pub fn sections(&self) -> &[String] {
        &self.sections
    }

    /// Whether the file has section `name`.
    pub fn has_section(&self, name: &str) -> bool {
        self.sections.iter().any(|s| s == name)
    }

    /// Section `name` as `T` (its keys checked by `T`'s own
    /// `deny_unknown_fields`), or `T::default()` when the file has none.
    pub fn section<T: DeserializeOwned + Default>(&self, name: &str) -> Result<T, ConfigError> {
        Ok(self
            .deserialize_with(PickSection::<T>::new(name))?
            .unwrap_or_default())
    }

    /// Section `S` (its defaults when the file has none), validated by
    /// `S` itself, errors located in the text.
    pub fn take<S: Section>(&self) -> Result<S, ConfigError> {
        let section: S = self.section(S::NAME)?;
        section.validate(&self.file).map_err(|e| self.locate(e))?;
        Ok(section)
    }

    /// The whole file as `T`, a struct of sections: its top-level keys
    /// not named by `T` are left for other crates (`T` must not deny them).
    pub fn sections_as<T: DeserializeOwned>(&self) -> Result<T, ConfigError> {
        self.deserialize_with(PhantomData::<T>)
    }

    fn deserialize_with<V, S>(&self, seed: S) -> Result<V, ConfigError>
    where
        S: for<'de> DeserializeSeed<'de, Value = V>,
    {
        let de = toml::Deserializer::parse(&self.text).map_err(|e| ConfigError {
            line: e.span().map(|s| line_of(&self.text, s.start)),
            ..ConfigError::new(&self.file, "", e.message())
        })?;
        let mut track = serde_path_to_error::Track::new();
        let tracked = serde_path_to_error::Deserializer::new(de, &mut track);
        seed.deserialize(tracked).map_err(|inner: toml::de::Error| {
            let path = track.path().to_string();
            let key = if path == "." { String::new() } else { path };
            let line = inner
                .span()
                .map(|s| line_of(&self.text, s.start))
                .or_else(|| find_key_line(&self.text, &key));
            ConfigError {
                line,
                ..ConfigError::new(&self.file, key, inner.message())
            }
        })
    }

    /// An error at `key`, with its line located in the text.
    pub fn error(&self, key: impl Into<String>, problem: impl Into<String>) -> ConfigError {
        let key = key.into();
        ConfigError {
            line: find_key_line(&self.text, &key),
            ..ConfigError::new(&self.file, key, problem)
        }
    }

    /// Gives an error `validate` found in this file its line (an error
    /// about another file, e.g. a waypoint CSV, keeps its own).
    pub fn locate(&self, mut e: ConfigError) -> ConfigError {
        if e.file == self.file && e.line.is_none() {
            e.line = find_key_line(&self.text, &e.key);
        }
        e
    }

    /// A section not in `known` is an error that lists them.
    pub fn deny_unknown_sections(&self, known: &[&str]) -> Result<(), ConfigError> {
        match self.sections.iter().find(|s| !known.contains(&s.as_str())) {
            None => Ok(()),
            Some(s) => Err(self.error(
                s.as_str(),
                format!(
                    "unknown section, expected one of {}",
                    known
                        .iter()
                        .map(|k| format!("`{k}`"))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )),
        }
    }
}

/// Deserializes one top-level key of a map and skips the rest.
struct PickSection<T> {
    name: String,
    _t: PhantomData<T>,
}

impl<T> PickSection<T> {
    fn new(name: &str) -> Self {
        PickSection {
            name: name.to_string(),
            _t: PhantomData,
        }
    }
}

impl<'de, T: DeserializeOwned> DeserializeSeed<'de> for PickSection<T> {
    type Value = Option<T>;

    fn deserialize<D: serde::Deserializer<'de>>(self, d: D) -> Result<Option<T>, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de, T: DeserializeOwned> Visitor<'de> for PickSection<T> {
    type Value = Option<T>;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "a configuration with an optional `{}` section",
            self.name
        )
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Option<T>, A::Error> {
        let mut found = None;
        while let Some(key) = map.next_key::<String>()? {
            if key == self.name {
                found = Some(map.next_value::<T>()?);
            } else {
                map.next_value::<IgnoredAny>()?;
            }
        }
        Ok(found)
    }
}

/// 1-based line of a byte offset.
pub(crate) fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())]
        .bytes()
        .filter(|&b| b == b'\n')
        .count()
        + 1
}

/// Best-effort line of a dotted key in the TOML text: the `leaf =` line inside
/// the `[parent]` table, or the `[key]` header for tables.
pub(crate) fn find_key_line(text: &str, key: &str) -> Option<usize> {
    let (parent, leaf) = match key.rsplit_once('.') {
        Some((p, l)) => (p, l),
        None => ("", key),
    };
    let leaf = leaf.split('[').next().unwrap_or(leaf);
    let mut table = String::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if let Some(h) = line.strip_prefix('[') {
            table = h
                .trim_start_matches('[')
                .split(']')
                .next()
                .unwrap_or("")
                .trim()
                .to_string();
            if table == key {
                return Some(i + 1);
            }
            continue;
        }
        if table == parent
            && let Some((k, _)) = line.split_once('=')
            && k.trim() == leaf
        {
            return Some(i + 1);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Default, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields, default)]
    struct Net {
        port: u16,
        host: String,
    }

    const TEXT: &str = "[machine]\nmass_kg = 3.0\n\n[net]\nport = 7\nhost = \"a\"\n";

    #[test]
    fn a_section_is_taken_alone_and_defaults_when_absent() {
        let doc = Document::parse(TEXT, "t.toml").unwrap();
        assert_eq!(doc.sections(), ["machine", "net"]);
        assert!(doc.has_section("net") && !doc.has_section("nett"));
        let net: Net = doc.section("net").unwrap();
        assert_eq!(
            net,
            Net {
                port: 7,
                host: "a".into()
            }
        );
        let other: Net = doc.section("other").unwrap();
        assert_eq!(other, Net::default());
    }

    #[test]
    fn errors_name_file_key_and_line() {
        let doc = Document::parse(&TEXT.replace("port = 7", "port = \"x\""), "t.toml").unwrap();
        let e = doc.section::<Net>("net").unwrap_err();
        assert_eq!((e.file.as_str(), e.key.as_str()), ("t.toml", "net.port"));
        assert_eq!(e.line, Some(5), "{e}");
        let doc = Document::parse(&TEXT.replace("host", "hots"), "t.toml").unwrap();
        let e = doc.section::<Net>("net").unwrap_err();
        assert!(e.problem.contains("unknown field `hots`"), "{e}");
        assert_eq!(e.line, Some(6), "{e}");
        let e = Document::parse("[net\n", "t.toml").unwrap_err();
        assert_eq!((e.key.as_str(), e.line), ("", Some(1)));
    }

    #[test]
    fn an_unknown_section_is_an_error() {
        let doc = Document::parse(TEXT, "t.toml").unwrap();
        doc.deny_unknown_sections(&["machine", "net"]).unwrap();
        let e = doc.deny_unknown_sections(&["machine", "nett"]).unwrap_err();
        assert_eq!((e.key.as_str(), e.line), ("net", Some(4)));
        assert!(e.problem.contains("`nett`"), "{e}");
    }

    #[test]
    fn finds_lines_of_nested_keys() {
        let text = "[a]\nx = 1\n[a.b]\nx = 2\ny = 3\n";
        assert_eq!(find_key_line(text, "a.x"), Some(2));
        assert_eq!(find_key_line(text, "a.b.x"), Some(4));
        assert_eq!(find_key_line(text, "a.b"), Some(3));
        assert_eq!(find_key_line(text, "a.b.z"), None);
    }
}
