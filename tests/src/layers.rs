//! The house's layers, checked: every crate of the workspace has one layer (the crate table of
//! `README.md`, repeated in `ARCHITECTURE.md`), and a crate depends only on crates of lower
//! layers, in every dependency table of its manifest (normal, dev, build, per target).
//!
//! [`LayerTable::parse`] reads a table from Markdown; [`check`] compares it with the
//! manifests and names every edge that breaks the rule. The integration test `layers` runs it
//! over the real workspace; the unit tests below show it failing on manifests that break it.

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

/// One row of the crate table: a crate, its folder and its layer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Row {
    /// The layer's number (1 is the bottom).
    pub layer: u32,
    /// The layer's name, as the table writes it (`contract and formats`).
    pub layer_name: String,
    /// The package name (`posebus-transport`).
    pub package: String,
    /// The folder, relative to the workspace root (`shm-schema/transport`).
    pub folder: String,
}

/// The crate table of a Markdown document.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LayerTable {
    /// Its rows, in the document's order.
    pub rows: Vec<Row>,
}

impl LayerTable {
    /// Reads the rows of the first table whose header starts with `| layer | crate | folder |`:
    /// the layer cell is `N name`, the crate and folder cells are in backticks.
    ///
    /// # Errors
    /// When there is no such table or a row does not have that form.
    pub fn parse(markdown: &str) -> Result<Self, String> {
        let mut lines = markdown.lines().map(str::trim);
        lines
            .by_ref()
            .find(|l| {
                let cells = cells(l);
                cells.len() >= 3 && cells[..3] == ["layer", "crate", "folder"]
            })
            .ok_or("no table with the header | layer | crate | folder |")?;
        let mut rows = Vec::new();
        for line in lines.skip(1).take_while(|l| l.starts_with('|')) {
            let c = cells(line);
            let [layer, package, folder, ..] = c.as_slice() else {
                return Err(format!("a row with fewer than three cells: {line}"));
            };
            let (number, name) = layer
                .split_once(' ')
                .ok_or_else(|| format!("layer cell {layer:?} is not `N name`"))?;
            let unquote = |cell: &str| {
                cell.strip_prefix('`')
                    .and_then(|c| c.strip_suffix('`'))
                    .map(str::to_string)
                    .ok_or_else(|| format!("{cell:?} is not in backticks: {line}"))
            };
            rows.push(Row {
                layer: number
                    .parse()
                    .map_err(|_| format!("layer cell {layer:?} does not start with a number"))?,
                layer_name: name.to_string(),
                package: unquote(package)?,
                folder: unquote(folder)?,
            });
        }
        if rows.is_empty() {
            return Err("the crate table has no rows".into());
        }
        Ok(Self { rows })
    }

    /// The row of `package`.
    pub fn row(&self, package: &str) -> Option<&Row> {
        self.rows.iter().find(|r| r.package == package)
    }
}

fn cells(line: &str) -> Vec<&str> {
    let Some(inner) = line.strip_prefix('|') else {
        return Vec::new();
    };
    inner
        .strip_suffix('|')
        .unwrap_or(inner)
        .split('|')
        .map(str::trim)
        .collect()
}

/// A workspace member's manifest: its folder and its parsed `Cargo.toml`.
#[derive(Debug, Clone)]
pub struct Manifest {
    /// The folder, relative to the workspace root.
    pub folder: String,
    /// The manifest.
    pub toml: toml::Table,
}

impl Manifest {
    /// The package name.
    pub fn package(&self) -> Option<&str> {
        self.toml.get("package")?.get("name")?.as_str()
    }

    /// Every dependency of every table (`dependencies`, `dev-dependencies`,
    /// `build-dependencies`, and the same under `target.*`), with the table's name.
    pub fn dependencies(&self) -> Vec<(String, &'static str)> {
        const KINDS: [&str; 3] = ["dependencies", "dev-dependencies", "build-dependencies"];
        let mut tables: Vec<&toml::Table> = vec![&self.toml];
        if let Some(targets) = self.toml.get("target").and_then(toml::Value::as_table) {
            tables.extend(targets.values().filter_map(toml::Value::as_table));
        }
        let mut out = Vec::new();
        for table in tables {
            for kind in KINDS {
                let Some(deps) = table.get(kind).and_then(toml::Value::as_table) else {
                    continue;
                };
                for (key, spec) in deps {
                    // `alias = { package = "real-name", ... }` depends on `real-name`.
                    let name = spec
                        .get("package")
                        .and_then(toml::Value::as_str)
                        .unwrap_or(key);
                    out.push((name.to_string(), kind));
                }
            }
        }
        out
    }
}

/// What breaks the rule.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Violation {
    /// A crate depends on a crate of its own or a higher layer.
    UpwardEdge {
        /// The depending crate and its layer.
        from: (String, u32),
        /// The crate depended on and its layer.
        to: (String, u32),
        /// The dependency table (`dependencies`, `dev-dependencies`, ...).
        kind: &'static str,
    },
    /// A workspace member the table does not list.
    Unlisted {
        /// The member's package name.
        package: String,
        /// Its folder.
        folder: String,
    },
    /// A crate the table lists in another folder than the workspace has it.
    WrongFolder {
        /// The package name.
        package: String,
        /// Where the table says it is.
        table: String,
        /// Where the workspace has it.
        workspace: String,
    },
    /// A crate the table lists that is no workspace member.
    NotAMember {
        /// The package name.
        package: String,
    },
}

impl fmt::Display for Violation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::UpwardEdge { from, to, kind } => write!(
                f,
                "{} (layer {}) depends on {} (layer {}) in [{kind}]: a crate may depend only on \
                 crates of lower layers",
                from.0, from.1, to.0, to.1
            ),
            Self::Unlisted { package, folder } => {
                write!(f, "{package} ({folder}) has no layer in the crate table")
            }
            Self::WrongFolder {
                package,
                table,
                workspace,
            } => write!(
                f,
                "{package} is in {workspace}, the crate table says {table}"
            ),
            Self::NotAMember { package } => write!(
                f,
                "the crate table lists {package}, which is not a workspace member"
            ),
        }
    }
}

/// Checks the manifests of the workspace's members against the table; every violation, in
/// a stable order.
pub fn check(table: &LayerTable, manifests: &[Manifest]) -> Vec<Violation> {
    let mut violations = Vec::new();
    let members: BTreeMap<&str, &Manifest> = manifests
        .iter()
        .filter_map(|m| Some((m.package()?, m)))
        .collect();
    for (package, manifest) in &members {
        match table.row(package) {
            None => violations.push(Violation::Unlisted {
                package: package.to_string(),
                folder: manifest.folder.clone(),
            }),
            Some(row) if row.folder != manifest.folder => violations.push(Violation::WrongFolder {
                package: package.to_string(),
                table: row.folder.clone(),
                workspace: manifest.folder.clone(),
            }),
            Some(_) => {}
        }
    }
    for row in &table.rows {
        if !members.contains_key(row.package.as_str()) {
            violations.push(Violation::NotAMember {
                package: row.package.clone(),
            });
        }
    }
    for (package, manifest) in &members {
        let Some(from) = table.row(package) else {
            continue;
        };
        for (dependency, kind) in manifest.dependencies() {
            let Some(to) = table.row(&dependency) else {
                // Not a workspace crate (or unlisted, reported above).
                continue;
            };
            if members.contains_key(dependency.as_str()) && to.layer >= from.layer {
                violations.push(Violation::UpwardEdge {
                    from: (from.package.clone(), from.layer),
                    to: (to.package.clone(), to.layer),
                    kind,
                });
            }
        }
    }
    violations
}

/// The manifests of the members of the workspace whose root is `root` (its `members` list;
/// no globs).
///
/// # Errors
/// When a manifest cannot be read or parsed.
pub fn workspace_manifests(root: &Path) -> Result<Vec<Manifest>, String> {
    let read = |path: &Path| -> Result<toml::Table, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        text.parse().map_err(|e| format!("{}: {e}", path.display()))
    };
    let workspace = read(&root.join("Cargo.toml"))?;
    let members = workspace
        .get("workspace")
        .and_then(|w| w.get("members"))
        .and_then(toml::Value::as_array)
        .ok_or("the root manifest has no [workspace] members")?;
    members
        .iter()
        .map(|m| {
            let folder = m.as_str().ok_or("a member that is not a string")?;
            Ok(Manifest {
                folder: folder.to_string(),
                toml: read(&root.join(folder).join("Cargo.toml"))?,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const TABLE: &str = "\
Some prose.

| layer | crate | folder | what it holds |
|---|---|---|---|
| 1 contract | `a-schema` | `schema` | types |
| 2 infrastructure | `a-transport` | `transport` | channels |
| 2 infrastructure | `a-rt` | `rt` | loops |
| 3 processes | `a-driver` | `drivers/one` | a driver |

More prose.
";

    fn manifest(folder: &str, text: &str) -> Manifest {
        Manifest {
            folder: folder.into(),
            toml: text.parse().unwrap(),
        }
    }

    fn workspace(transport_deps: &str) -> Vec<Manifest> {
        vec![
            manifest("schema", "[package]\nname = \"a-schema\"\n"),
            manifest(
                "transport",
                &format!("[package]\nname = \"a-transport\"\n{transport_deps}"),
            ),
            manifest(
                "rt",
                "[package]\nname = \"a-rt\"\n[dependencies]\na-schema.workspace = true\n",
            ),
            manifest(
                "drivers/one",
                "[package]\nname = \"a-driver\"\n[dependencies]\na-rt = { path = \"../../rt\" }\n\
                 a-transport.workspace = true\nserde = \"1\"\n",
            ),
        ]
    }

    #[test]
    fn the_table_is_read_from_markdown() {
        let table = LayerTable::parse(TABLE).unwrap();
        assert_eq!(table.rows.len(), 4);
        assert_eq!(
            table.rows[1],
            Row {
                layer: 2,
                layer_name: "infrastructure".into(),
                package: "a-transport".into(),
                folder: "transport".into(),
            }
        );
        assert!(LayerTable::parse("| a | b |\n|---|---|\n").is_err());
        assert!(
            LayerTable::parse("| layer | crate | folder |\n|---|---|---|\n| x | `a` | `b` |")
                .is_err()
        );
    }

    #[test]
    fn downward_edges_pass() {
        let table = LayerTable::parse(TABLE).unwrap();
        assert_eq!(
            check(
                &table,
                &workspace("[dependencies]\na-schema.workspace = true\n")
            ),
            []
        );
    }

    #[test]
    fn an_edge_within_a_layer_is_named() {
        let table = LayerTable::parse(TABLE).unwrap();
        let violations = check(
            &table,
            &workspace("[dependencies]\na-rt.workspace = true\n"),
        );
        assert_eq!(
            violations,
            [Violation::UpwardEdge {
                from: ("a-transport".into(), 2),
                to: ("a-rt".into(), 2),
                kind: "dependencies",
            }]
        );
        assert_eq!(
            violations[0].to_string(),
            "a-transport (layer 2) depends on a-rt (layer 2) in [dependencies]: a crate may \
             depend only on crates of lower layers"
        );
    }

    #[test]
    fn an_upward_edge_in_a_dev_or_target_table_is_named() {
        let table = LayerTable::parse(TABLE).unwrap();
        for (deps, kind) in [
            (
                "[dev-dependencies]\na-driver.workspace = true\n",
                "dev-dependencies",
            ),
            (
                "[target.'cfg(unix)'.build-dependencies]\nrenamed = { package = \"a-driver\", path = \"x\" }\n",
                "build-dependencies",
            ),
        ] {
            assert_eq!(
                check(&table, &workspace(deps)),
                [Violation::UpwardEdge {
                    from: ("a-transport".into(), 2),
                    to: ("a-driver".into(), 3),
                    kind,
                }],
                "{deps}"
            );
        }
    }

    #[test]
    fn unlisted_misplaced_and_missing_crates_are_named() {
        let table = LayerTable::parse(TABLE).unwrap();
        let mut members = workspace("");
        members[3].folder = "elsewhere/one".into();
        members.push(manifest("tools/new", "[package]\nname = \"a-new\"\n"));
        members.remove(0);
        let violations = check(&table, &members);
        assert!(violations.contains(&Violation::Unlisted {
            package: "a-new".into(),
            folder: "tools/new".into()
        }));
        assert!(violations.contains(&Violation::WrongFolder {
            package: "a-driver".into(),
            table: "drivers/one".into(),
            workspace: "elsewhere/one".into()
        }));
        assert!(violations.contains(&Violation::NotAMember {
            package: "a-schema".into()
        }));
    }
}
