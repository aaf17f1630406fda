//! What the tools (eval, bench, soak, clocks) share: a variant of one of the repository's
//! pipelines, written as an overlay on it (`base = ...` and only what the variant changes), so
//! a variant is edited as parsed TOML and reads as what it changes.

use anyhow::{Context as _, Result};
use std::path::{Path, PathBuf};

/// A pipeline variant: the base file and the values it sets or removes.
pub struct Variant {
    base: PathBuf,
    overlay: toml::Table,
    remove: Vec<String>,
}

fn absolute(path: &Path) -> Result<String> {
    Ok(std::fs::canonicalize(path).with_context(|| format!("cannot find {}", path.display()))?.to_string_lossy().into_owned())
}

impl Variant {
    /// A variant of `base` (a pipeline file, itself possibly an overlay).
    pub fn of(base: &Path) -> Result<Self> {
        Ok(Self { base: PathBuf::from(absolute(base)?), overlay: toml::Table::new(), remove: Vec::new() })
    }

    /// Sets the value at a dotted path (`"stages.capture.params.rate_hz"`).
    pub fn set(&mut self, dotted: &str, value: impl Into<toml::Value>) -> &mut Self {
        let mut keys: Vec<&str> = dotted.split('.').collect();
        let last = keys.pop().expect("a dotted path");
        let mut table = &mut self.overlay;
        for key in keys {
            table = table
                .entry(key.to_owned())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .unwrap_or_else(|| panic!("{dotted}: {key} is set to a value, not a table"));
        }
        table.insert(last.to_owned(), value.into());
        self
    }

    /// Removes the base's entry at a dotted path (it must be there).
    pub fn remove(&mut self, dotted: &str) -> &mut Self {
        self.remove.push(dotted.to_owned());
        self
    }

    /// Plays `scenario` (the simulator's camera, the controller's stand-in, the install the
    /// operator would enter, the scoring) with `camera`'s intrinsics.
    pub fn session(&mut self, scenario: &Path, camera: &Path) -> Result<&mut Self> {
        let (scenario, camera) = (absolute(scenario)?, absolute(camera)?);
        self.set("stages.capture.params.source", format!("sim:{scenario}"))
            .set("stages.robot.params.scenario", scenario.clone())
            .set("stages.extrinsics.params.install.scenario", scenario.clone())
            .set("stages.extrinsics.params.camera", camera);
        if !self.remove.iter().any(|r| r == "stages.score") {
            self.set("stages.score.params.scenario", scenario);
        }
        Ok(self)
    }

    /// Without the scoring sink and the truth it reads (what a plant runs).
    pub fn unscored(&mut self) -> &mut Self {
        self.remove("stages.score").remove("stages.capture.outputs.truth");
        self.overlay.get_mut("stages").and_then(|s| s.as_table_mut()).map(|s| s.remove("score"));
        self
    }

    /// Writes the variant as `out/<name>.toml`, recording its runs under `out`.
    pub fn write(&mut self, out: &Path, name: &str) -> Result<PathBuf> {
        std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
        self.set("run.recordings_dir", absolute(out)?);
        let mut file = toml::Table::new();
        file.insert("base".into(), self.base.to_string_lossy().into_owned().into());
        if !self.remove.is_empty() {
            file.insert("remove".into(), toml::Value::Array(self.remove.iter().cloned().map(toml::Value::String).collect()));
        }
        file.extend(self.overlay.clone());
        let path = out.join(format!("{name}.toml"));
        std::fs::write(&path, toml::to_string(&file)?).with_context(|| format!("cannot write {}", path.display()))?;
        Ok(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A variant of the repository's pipeline resolves to the base with its changes, nothing else.
    #[test]
    fn a_variant_is_its_base_with_its_changes() {
        let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
        let out = std::env::temp_dir().join(format!("sgloc-variant-{}", std::process::id()));
        let path = Variant::of(&repo.join("pipeline.paper.toml"))
            .unwrap()
            .set("stages.capture.params.rate_hz", 0.0)
            .unscored()
            .write(&out, "v")
            .unwrap();
        let variant = sgloc_runtime::PipelineConfig::load(&path).unwrap();
        let paper = sgloc_runtime::PipelineConfig::load(&repo.join("pipeline.paper.toml")).unwrap();
        assert_eq!(variant.dir, paper.dir, "relative paths start where the base's do");
        assert_eq!(variant.recordings_dir(), std::fs::canonicalize(&out).unwrap());
        assert!(!variant.stages.contains_key("score") && paper.stages.contains_key("score"));
        assert!(!variant.stages["capture"].outputs.contains_key("truth"));
        assert_eq!(variant.stages["capture"].params["rate_hz"].as_float(), Some(0.0));
        assert_eq!(variant.stages["detect"].params, paper.stages["detect"].params);
        assert_eq!(variant.stages["extrinsics"], paper.stages["extrinsics"]);
        let _ = std::fs::remove_dir_all(&out);
    }
}
