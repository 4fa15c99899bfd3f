//! Short names for configuration paths ([`FLAG_ALIASES`]: `train` flags, `sweep` axes, what
//! `--resume` compares) and setting any field by its dotted path.

use super::*;

/// A short name for configuration paths: a `train` flag (and `bench train`'s), a `sweep`
/// axis, and what `--resume` compares. The one table of them is [`FLAG_ALIASES`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FlagAlias {
    /// The `train` flag, where there is one.
    pub flag: Option<&'static str>,
    /// The name a sweep axis takes.
    pub name: &'static str,
    /// The paths it sets, all to the same value.
    pub paths: &'static [&'static str],
    /// A stage length: setting it scales the stage's schedule along
    /// ([`StageConfig::scale_schedule_to`]).
    pub stage_length: bool,
}

const fn alias(
    flag: Option<&'static str>,
    name: &'static str,
    paths: &'static [&'static str],
    stage_length: bool,
) -> FlagAlias {
    FlagAlias {
        flag,
        name,
        paths,
        stage_length,
    }
}

/// Every flag and sweep axis that stands for configuration paths.
pub const FLAG_ALIASES: &[FlagAlias] = &[
    alias(Some("--downscale"), "downscale", &["downscale"], false),
    alias(
        Some("--coarse-iters"),
        "coarse_iters",
        &["coarse.iters"],
        true,
    ),
    alias(Some("--fine-iters"), "fine_iters", &["fine.iters"], true),
    alias(Some("--rays"), "rays", &["coarse.rays", "fine.rays"], false),
    alias(Some("--seed"), "seed", &["seed"], false),
    alias(Some("--motion"), "motion", &["effects.motion"], false),
    alias(
        Some("--silhouette"),
        "silhouette",
        &["coarse.weights.alpha", "fine.weights.alpha"],
        false,
    ),
    alias(
        Some("--large-motion"),
        "large_motion",
        &["effects.large_motion"],
        false,
    ),
    alias(
        Some("--occlusion"),
        "occlusion",
        &["effects.occlusion"],
        false,
    ),
    alias(
        Some("--view-dependent"),
        "view_dependent",
        &["effects.view_dependent"],
        false,
    ),
    alias(
        Some("--background"),
        "background",
        &["effects.background"],
        false,
    ),
    alias(None, "deform_voxels", &["fine.deform_voxels"], false),
    alias(None, "radiance_voxels", &["fine.radiance_voxels"], false),
];

impl FlagAlias {
    /// The alias of `flag` (`--rays`) or of a sweep axis `name` (`rays`).
    pub fn find(flag_or_name: &str) -> Option<&'static FlagAlias> {
        FLAG_ALIASES
            .iter()
            .find(|a| a.flag == Some(flag_or_name) || a.name == flag_or_name)
    }

    /// Whether `a` and `b` differ at any of its paths.
    pub fn differs(&self, a: &TrainConfig, b: &TrainConfig) -> bool {
        let (a, b) = (serde_json::to_value(a).ok(), serde_json::to_value(b).ok());
        self.paths.iter().any(|p| {
            let at = |v: &Option<serde_json::Value>| {
                v.as_ref()
                    .and_then(|v| v.pointer(&format!("/{}", p.replace('.', "/"))))
                    .cloned()
            };
            at(&a) != at(&b)
        })
    }
}

impl TrainConfig {
    /// Sets every path of `alias` to `value` (JSON, or a bare word as a string); a stage
    /// length scales its stage's schedule along.
    pub fn set_alias(&mut self, alias: &FlagAlias, value: &str) -> Result<(), ConfigError> {
        if alias.stage_length {
            let n: u32 = value.parse().map_err(|_| ConfigError::BadValue {
                key: alias.paths[0].into(),
                value: value.into(),
                message: "not a whole number".into(),
            })?;
            for path in alias.paths {
                match path.split('.').next() {
                    Some("coarse") => self.coarse.scale_schedule_to(n),
                    _ => self.fine.scale_schedule_to(n),
                }
            }
            return Ok(());
        }
        for path in alias.paths {
            self.set(path, value)?;
        }
        Ok(())
    }

    /// Sets the field at `key` (a dotted path such as `fine.deform_voxels`) from `value`
    /// (JSON, or a bare string), keeping the result a valid configuration document.
    pub fn set(&mut self, key: &str, value: &str) -> Result<(), ConfigError> {
        let mut doc = serde_json::to_value(&*self).map_err(|e| invalid(key, e.to_string()))?;
        let mut node = &mut doc;
        let mut path = Vec::new();
        for part in key.split('.') {
            path.push(part);
            let here = path.join(".");
            let obj = node
                .as_object_mut()
                .ok_or_else(|| invalid(&here, "is not a group of fields"))?;
            let known = obj.keys().cloned().collect::<Vec<_>>().join(", ");
            node = obj.get_mut(part).ok_or_else(|| ConfigError::UnknownKey {
                key: here.clone(),
                known,
            })?;
        }
        let parsed = serde_json::from_str::<serde_json::Value>(value)
            .unwrap_or_else(|_| serde_json::Value::String(value.to_string()));
        *node = parsed;
        *self = serde_json::from_value(doc).map_err(|e| ConfigError::BadValue {
            key: key.into(),
            value: value.into(),
            message: e.to_string(),
        })?;
        Ok(())
    }
}
