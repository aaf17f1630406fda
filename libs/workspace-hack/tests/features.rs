//! The README's commands compile each dependency once: every dependency `cargo run --bin sgloc`
//! compiles is compiled with the same features by `cargo build --workspace --bins` before it, and
//! every dependency of that build with the same features by the tests' build (`cargo test
//! --workspace`, which adds the dev-dependencies), so each command reuses what the last built.

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Command;

/// `cargo tree`'s packages with their features, one line each (`name vX (path) features`),
/// resolved over the edges given: without dev-dependencies Cargo resolves as the bins' build does.
fn packages_with_features(packages: &[&str], edges: &str) -> BTreeSet<String> {
    // Cargo's values as it runs the test, not those compiled in: a target directory shared by
    // two checkouts may hand this one a binary built in the other, whose paths are gone.
    let var = |name: &str, built: &str| std::env::var_os(name).unwrap_or_else(|| built.into());
    let workspace = Path::new(&var("CARGO_MANIFEST_DIR", env!("CARGO_MANIFEST_DIR"))).join("../..");
    let output = Command::new(var("CARGO", env!("CARGO")))
        .current_dir(&workspace)
        .args([
            "tree", "--locked", "--prefix", "none", "--format", "{p} {f}", "--edges", edges,
        ])
        .args(packages)
        .output()
        .expect("cargo runs");
    assert!(
        output.status.success(),
        "cargo tree {packages:?} --edges {edges} failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8(output.stdout)
        .expect("cargo tree prints UTF-8")
        .lines()
        .map(|line| line.trim_end_matches(" (*)").trim_end().to_owned())
        .filter(|line| !line.is_empty())
        .collect()
}

/// What `later` would rebuild of what `earlier` built: the lines of `earlier` not in `later`,
/// each with the features `later` has for that package.
fn rebuilt(earlier: &BTreeSet<String>, later: &BTreeSet<String>) -> Vec<String> {
    earlier
        .difference(later)
        .map(|line| {
            let name = line.split(' ').next().unwrap_or(line);
            let in_later: Vec<&String> = later
                .iter()
                .filter(|l| l.split(' ').next() == Some(name))
                .collect();
            format!("  before: {line}\n  after: {in_later:?}")
        })
        .collect()
}

#[test]
fn the_main_command_runs_what_it_built() {
    let bins = packages_with_features(&["--workspace"], "no-dev");
    let run = packages_with_features(&["--package", "sgloc"], "no-dev");
    let rebuilt = rebuilt(&run, &bins);
    assert!(
        rebuilt.is_empty(),
        "`cargo run --bin sgloc` resolves these dependencies' features otherwise than the \
         workspace's bins, so it would rebuild them; ask for the features in \
         libs/workspace-hack/Cargo.toml:\n{}",
        rebuilt.join("\n")
    );
}

#[test]
fn the_tests_build_every_dependency_of_the_bins_with_the_bins_features() {
    let bins = packages_with_features(&["--workspace"], "no-dev");
    let tests = packages_with_features(&["--workspace"], "normal,build,dev");
    let rebuilt = rebuilt(&bins, &tests);
    assert!(
        rebuilt.is_empty(),
        "the tests' dev-dependencies change these dependencies' features, so the test command would \
         rebuild them (and all that depends on them) after the main command; ask for the tests' \
         features in libs/workspace-hack/Cargo.toml, or drop the dev-dependency's default features:\n{}",
        rebuilt.join("\n")
    );
}
