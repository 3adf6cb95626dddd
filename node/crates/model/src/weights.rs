//! Where trained networks live and what their files are called: a folder of
//! `NAME.safetensors` (the weights) + `NAME.json` ([`Checkpoint`]: config and training
//! options), or the default set shipped in `models/`, compiled into the library so that an
//! installed `defnet` runs from any folder.
//!
//! Names: the Oracle is [`ORACLE`]; the forecaster of horizon k is [`forecaster_name`]`(k)`,
//! optionally followed by an ablation suffix (`defnet_k5_noflow`).

use crate::train::Checkpoint;
use anyhow::{bail, ensure, Context, Result};
use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use tch::{nn, Tensor};

/// Name of the Oracle (the depth network of the current frame).
pub const ORACLE: &str = "oracle";
/// Prefix of the forecasters' names.
const FORECASTER_PREFIX: &str = "defnet_k";
/// Extension of the weights.
pub const WEIGHTS_EXT: &str = "safetensors";
/// Extension of the [`Checkpoint`] saved beside them.
pub const CONFIG_EXT: &str = "json";

/// Name of the forecaster of horizon `k` (frames): `defnet_k{k}`.
pub fn forecaster_name(k: usize) -> String {
    format!("{FORECASTER_PREFIX}{k}")
}

/// The horizon of a forecaster's name (`defnet_k5`, `defnet_k5_noflow` -> 5).
pub fn horizon_of(name: &str) -> Option<usize> {
    let digits: String = name
        .strip_prefix(FORECASTER_PREFIX)?
        .chars()
        .take_while(|c| c.is_ascii_digit())
        .collect();
    digits.parse().ok()
}

/// The shipped default networks (`models/` when the library was built).
const BUILTIN: &[(&str, &[u8])] = &[
    (
        "oracle.safetensors",
        include_bytes!("../../../../models/oracle.safetensors"),
    ),
    (
        "oracle.json",
        include_bytes!("../../../../models/oracle.json"),
    ),
    (
        "defnet_k5.safetensors",
        include_bytes!("../../../../models/defnet_k5.safetensors"),
    ),
    (
        "defnet_k5.json",
        include_bytes!("../../../../models/defnet_k5.json"),
    ),
    (
        "defnet_k10.safetensors",
        include_bytes!("../../../../models/defnet_k10.safetensors"),
    ),
    (
        "defnet_k10.json",
        include_bytes!("../../../../models/defnet_k10.json"),
    ),
];

/// A set of trained networks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WeightSet {
    /// The shipped defaults, compiled in.
    Builtin,
    /// A folder of `NAME.safetensors` + `NAME.json`.
    Folder(PathBuf),
}

impl WeightSet {
    /// The network `name` of this set.
    pub fn file(&self, name: &str) -> WeightFile {
        WeightFile {
            set: self.clone(),
            name: name.to_string(),
        }
    }

    /// The Oracle of this set.
    pub fn oracle(&self) -> WeightFile {
        self.file(ORACLE)
    }

    /// The forecaster of horizon `k` of this set.
    pub fn forecaster(&self, k: usize) -> WeightFile {
        self.file(&forecaster_name(k))
    }

    /// Every forecaster of the set (ablations included), sorted by name.
    pub fn forecasters(&self) -> Result<Vec<WeightFile>> {
        let mut names: Vec<String> = match self {
            WeightSet::Builtin => BUILTIN
                .iter()
                .map(|(f, _)| f.to_string())
                .collect::<Vec<_>>(),
            WeightSet::Folder(dir) => std::fs::read_dir(dir)
                .with_context(|| format!("reading {}", dir.display()))?
                .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
                .collect::<Vec<_>>(),
        }
        .into_iter()
        .filter_map(|f| {
            f.strip_suffix(&format!(".{WEIGHTS_EXT}"))
                .filter(|n| horizon_of(n).is_some())
                .map(str::to_string)
        })
        .collect();
        names.sort();
        Ok(names.iter().map(|n| self.file(n)).collect())
    }

    fn read(&self, file: &str) -> Result<Cow<'static, [u8]>> {
        match self {
            WeightSet::Builtin => BUILTIN
                .iter()
                .find(|(f, _)| *f == file)
                .map(|(_, b)| Cow::Borrowed(*b))
                .with_context(|| {
                    let have: Vec<&str> = BUILTIN.iter().map(|(f, _)| *f).collect();
                    format!("no built-in {file} (built-in: {})", have.join(", "))
                }),
            WeightSet::Folder(dir) => {
                let p = dir.join(file);
                Ok(Cow::Owned(
                    std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?,
                ))
            }
        }
    }
}

impl std::fmt::Display for WeightSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WeightSet::Builtin => write!(f, "the built-in weights"),
            WeightSet::Folder(d) => write!(f, "{}", d.display()),
        }
    }
}

/// One network of a [`WeightSet`]: `NAME.safetensors` and `NAME.json`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WeightFile {
    pub set: WeightSet,
    /// `oracle`, `defnet_k5`...
    pub name: String,
}

impl WeightFile {
    /// The bytes of `NAME.safetensors`.
    pub fn weights(&self) -> Result<Cow<'static, [u8]>> {
        self.set.read(&format!("{}.{WEIGHTS_EXT}", self.name))
    }

    /// `NAME.json`.
    pub fn checkpoint(&self) -> Result<Checkpoint> {
        let bytes = self.set.read(&format!("{}.{CONFIG_EXT}", self.name))?;
        serde_json::from_slice(&bytes).with_context(|| format!("parsing the config of {self}"))
    }

    /// Copies the weights into every variable of `vs`, which must all be in the file (extra
    /// tensors in the file are ignored).
    pub fn load_into(&self, vs: &mut nn::VarStore) -> Result<()> {
        let bytes = self.weights()?;
        load_safetensors(vs, &bytes).with_context(|| format!("loading {self}"))
    }
}

impl std::fmt::Display for WeightFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.set {
            WeightSet::Builtin => write!(f, "built-in {}", self.name),
            WeightSet::Folder(d) => write!(
                f,
                "{}",
                d.join(format!("{}.{WEIGHTS_EXT}", self.name)).display()
            ),
        }
    }
}

/// `dir/NAME.safetensors` (or `dir/NAME`, any extension) as a weight file.
impl From<&Path> for WeightFile {
    fn from(p: &Path) -> Self {
        let dir = p.parent().map(Path::to_path_buf).unwrap_or_default();
        let name = p
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        WeightSet::Folder(dir).file(&name)
    }
}

impl From<&PathBuf> for WeightFile {
    fn from(p: &PathBuf) -> Self {
        p.as_path().into()
    }
}

impl From<PathBuf> for WeightFile {
    fn from(p: PathBuf) -> Self {
        p.as_path().into()
    }
}

impl From<&WeightFile> for WeightFile {
    fn from(w: &WeightFile) -> Self {
        w.clone()
    }
}

/// What `VarStore::load` does for a `.safetensors` file, from bytes: each variable takes the
/// file's tensor of its name (and its precision).
pub fn load_safetensors(vs: &mut nn::VarStore, bytes: &[u8]) -> Result<()> {
    let st = safetensors::SafeTensors::deserialize(bytes).context("not a safetensors file")?;
    let tensors: HashMap<String, Tensor> = st
        .tensors()
        .into_iter()
        .map(|(name, view)| Ok((name, Tensor::try_from(view)?)))
        .collect::<Result<_, tch::TchError>>()?;
    for (name, mut var) in vs.variables() {
        let Some(src) = tensors.get(&name) else {
            bail!("variable {name} is not in the file");
        };
        tch::no_grad(|| -> Result<()> {
            var.set_data(&var.to_kind(src.kind()));
            var.f_copy_(&src.to_device(var.device()))
                .with_context(|| format!("variable {name}"))?;
            Ok(())
        })?;
    }
    Ok(())
}

/// A sky threshold ([`crate::config::ModelConfig::sky_threshold`], a logit: the published depth
/// is +inf above it) for the network `name` of a set, or for each of its networks that has
/// a sky head (`name: None`). Written `NAME=LOGIT` (`defnet_k5=3`) or `LOGIT`.
#[derive(Debug, Clone, PartialEq)]
pub struct SkyThreshold {
    pub name: Option<String>,
    pub logit: f64,
}

impl std::str::FromStr for SkyThreshold {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (name, value) = match s.split_once('=') {
            Some((n, v)) => (Some(n.trim()), v),
            None => (None, s),
        };
        let bad = || format!("{s:?}: expected [NAME=]LOGIT, e.g. defnet_k5=3 or 2.5");
        if name == Some("") {
            return Err(bad());
        }
        let logit: f64 = value.trim().parse().map_err(|_| bad())?;
        if !logit.is_finite() {
            return Err(format!("{s:?}: the threshold must be a finite logit"));
        }
        Ok(SkyThreshold {
            name: name.map(str::to_string),
            logit,
        })
    }
}

/// The threshold each network gets from `thresholds` (in order, a later one wins), given
/// the set's networks as (name, has a sky head). Refuses a name the set does not have, a
/// named network without a sky head, and an unnamed threshold when none has one: a
/// threshold that would silently change nothing.
pub fn resolve_sky_thresholds(
    networks: &[(&str, bool)],
    thresholds: &[SkyThreshold],
) -> Result<BTreeMap<String, f64>> {
    let mut out = BTreeMap::new();
    for t in thresholds {
        match &t.name {
            Some(name) => {
                let Some(&(_, sky)) = networks.iter().find(|(n, _)| n == name) else {
                    let have: Vec<&str> = networks.iter().map(|(n, _)| *n).collect();
                    bail!("no network {name} in the set (it has {})", have.join(", "));
                };
                ensure!(
                    sky,
                    "{name} has no sky head: a sky threshold means nothing to it"
                );
                out.insert(name.clone(), t.logit);
            }
            None => {
                let with: Vec<&str> = networks
                    .iter()
                    .filter(|(_, sky)| *sky)
                    .map(|(n, _)| *n)
                    .collect();
                ensure!(!with.is_empty(), "no network of the set has a sky head");
                for n in with {
                    out.insert(n.to_string(), t.logit);
                }
            }
        }
    }
    Ok(out)
}

/// Writes `logit` as the sky threshold into `dir/NAME.json` (the weights stay as they are;
/// the file is replaced whole, so a failed write leaves the old one). Only that field
/// changes: the rest of the JSON is written back as it was read, so a file from before a
/// config field existed does not gain it.
pub fn write_sky_threshold(dir: &Path, name: &str, logit: f64) -> Result<()> {
    let file = WeightSet::Folder(dir.to_path_buf()).file(name);
    let c = file.checkpoint()?;
    ensure!(c.config.sky_head, "{file} has no sky head");
    let path = dir.join(format!("{name}.{CONFIG_EXT}"));
    let mut json: serde_json::Value = serde_json::from_slice(
        &std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?,
    )
    .with_context(|| format!("parsing {}", path.display()))?;
    json["config"]["sky_threshold"] = serde_json::json!(logit);
    let tmp = dir.join(format!(".{name}.{CONFIG_EXT}.tmp"));
    std::fs::write(&tmp, serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, &path).with_context(|| format!("replacing {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_horizons() {
        assert_eq!(forecaster_name(5), "defnet_k5");
        assert_eq!(horizon_of("defnet_k10"), Some(10));
        assert_eq!(horizon_of("defnet_k5_noflow"), Some(5));
        assert_eq!(horizon_of("oracle"), None);
        assert_eq!(horizon_of("defnet_kx"), None);
    }

    #[test]
    fn builtin_set_is_the_shipped_folder() {
        let shipped =
            WeightSet::Folder(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../models"));
        for f in [ORACLE.to_string(), forecaster_name(5), forecaster_name(10)] {
            let (b, s) = (WeightSet::Builtin.file(&f), shipped.file(&f));
            assert_eq!(b.weights().unwrap(), s.weights().unwrap(), "{f}");
            assert_eq!(
                b.checkpoint().unwrap().config,
                s.checkpoint().unwrap().config,
                "{f}"
            );
        }
        let names: Vec<String> = WeightSet::Builtin
            .forecasters()
            .unwrap()
            .into_iter()
            .map(|w| w.name)
            .collect();
        assert_eq!(names, ["defnet_k10", "defnet_k5"]);
        assert!(WeightSet::Builtin.file("nope").weights().is_err());
    }

    #[test]
    fn bytes_load_as_var_store_load_does() {
        let path =
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../models/oracle.safetensors");
        let cfg = WeightFile::from(&path).checkpoint().unwrap().config;
        let mut a = nn::VarStore::new(tch::Device::Cpu);
        let _oa = crate::nets::Oracle::new(&a.root(), &cfg);
        a.load(&path).unwrap();
        let mut b = nn::VarStore::new(tch::Device::Cpu);
        let _ob = crate::nets::Oracle::new(&b.root(), &cfg);
        WeightSet::Builtin.oracle().load_into(&mut b).unwrap();
        let (va, vb) = (a.variables(), b.variables());
        assert_eq!(va.len(), vb.len());
        for (n, t) in &va {
            assert!(t.equal(&vb[n]), "{n}");
        }
        let mut c = nn::VarStore::new(tch::Device::Cpu);
        let _oc = crate::nets::Oracle::new(&c.root(), &cfg);
        let err = load_safetensors(&mut c, b"not a file").unwrap_err();
        assert!(format!("{err:#}").contains("safetensors"), "{err:#}");
    }

    #[test]
    fn sky_thresholds_parse_and_resolve() {
        let t = |s: &str| s.parse::<SkyThreshold>();
        assert_eq!(
            t("defnet_k5=3").unwrap(),
            SkyThreshold {
                name: Some("defnet_k5".into()),
                logit: 3.0
            }
        );
        assert_eq!(t(" -1.5 ").unwrap().name, None);
        for bad in ["", "=3", "k5=", "x", "oracle=inf", "nan"] {
            assert!(t(bad).is_err(), "{bad}");
        }
        let set = [("oracle", true), ("defnet_k5", true), ("defnet_k10", false)];
        let r =
            resolve_sky_thresholds(&set, &[t("2").unwrap(), t("defnet_k5=3").unwrap()]).unwrap();
        assert_eq!(
            r.into_iter().collect::<Vec<_>>(),
            [("defnet_k5".to_string(), 3.0), ("oracle".to_string(), 2.0)]
        );
        let err = |x: &str, set: &[(&str, bool)]| {
            format!(
                "{:#}",
                resolve_sky_thresholds(set, &[t(x).unwrap()]).unwrap_err()
            )
        };
        assert!(err("defnet_k10=1", &set).contains("no sky head"));
        assert!(err("defnet_k7=1", &set).contains("no network defnet_k7"));
        assert!(err("1", &[("oracle", false)]).contains("no network of the set"));
    }

    #[test]
    fn a_sky_threshold_written_changes_only_that_field() {
        let models = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../models");
        let dir = tempfile::tempdir().unwrap();
        for f in ["defnet_k5.json", "defnet_k5.safetensors", "w8/oracle.json"] {
            let to = dir.path().join(f.replace("w8/", "w8_"));
            std::fs::copy(models.join(f), to).unwrap();
        }
        let before: serde_json::Value =
            serde_json::from_slice(&std::fs::read(models.join("defnet_k5.json")).unwrap()).unwrap();
        write_sky_threshold(dir.path(), "defnet_k5", -1.25).unwrap();
        let after: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("defnet_k5.json")).unwrap())
                .unwrap();
        let mut expected = before.clone();
        expected["config"]["sky_threshold"] = serde_json::json!(-1.25);
        assert_ne!(before, after);
        assert_eq!(after, expected);
        let set = WeightSet::Folder(dir.path().to_path_buf());
        assert_eq!(
            set.file("defnet_k5")
                .checkpoint()
                .unwrap()
                .config
                .sky_threshold,
            -1.25
        );
        // W8's Oracle has no sky head: refused, and its file is left as it was.
        let w8 = std::fs::read(dir.path().join("w8_oracle.json")).unwrap();
        let e = write_sky_threshold(dir.path(), "w8_oracle", 1.0).unwrap_err();
        assert!(format!("{e:#}").contains("no sky head"), "{e:#}");
        assert_eq!(
            std::fs::read(dir.path().join("w8_oracle.json")).unwrap(),
            w8
        );
        assert!(write_sky_threshold(dir.path(), "nope", 1.0).is_err());
    }
}
