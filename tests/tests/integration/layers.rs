//! The house's layers hold: every crate of the workspace is in the crate table of
//! `README.md` (the same table as in `ARCHITECTURE.md`) in its folder, and every dependency
//! of every manifest points to a lower layer.

use std::path::PathBuf;

use posebus_tests::layers::{LayerTable, check, workspace_manifests};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn table(file: &str) -> LayerTable {
    let text = std::fs::read_to_string(root().join(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
    LayerTable::parse(&text).unwrap_or_else(|e| panic!("{file}: {e}"))
}

#[test]
fn every_crate_has_a_layer_and_depends_only_on_lower_layers() {
    let readme = table("README.md");
    assert_eq!(
        readme,
        table("ARCHITECTURE.md"),
        "README.md and ARCHITECTURE.md list different layers"
    );
    let manifests = workspace_manifests(&root()).unwrap();
    let violations = check(&readme, &manifests);
    assert!(
        violations.is_empty(),
        "the manifests break the layers:\n{}",
        violations
            .iter()
            .map(|v| format!("  {v}"))
            .collect::<Vec<_>>()
            .join("\n")
    );
    // The rows are in layer order, as the documents promise.
    assert!(readme.rows.windows(2).all(|w| w[0].layer <= w[1].layer));
}
