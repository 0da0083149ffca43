//! Checkpoints: a run's parameters, Adam's moments and the RNG in one
//! safetensors file, with the method, configuration and counters in its
//! header.

use nn::{Adam, ParamStore, Rng};
use serde::{Deserialize, Serialize};

use crate::oc::config::TrainConfig;
use crate::oc::error::TrainError;
use crate::oc::method::Method;

/// Counters of a run (saved in checkpoints).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    /// Finished training episodes.
    pub episodes: u64,
    /// Episodes started (the next episode's index).
    pub started: u64,
    /// Option choices made (0 for the atomic method).
    pub decisions: u64,
    /// Macro-actions run, the decision points that drive epsilon (for the
    /// atomic method: its actions, one per step).
    pub macro_steps: u64,
    /// Atomic steps run.
    pub atomic_steps: u64,
    /// Updates done.
    pub updates: u64,
}

/// The run description in a checkpoint's header.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Layout version.
    pub format: u32,
    /// The method.
    pub method: Method,
    /// The configuration.
    pub config: TrainConfig,
    /// The counters when it was written.
    pub counters: Counters,
    /// Adam's step count.
    pub adam_t: u64,
    /// ChaCha seed, hex.
    pub rng_seed: String,
    /// ChaCha word position.
    pub rng_pos: String,
    /// Every rank's own counters and sampling state, in rank order, when a
    /// data-parallel run wrote it (`counters` are then the run's totals);
    /// empty for one process.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ranks: Vec<RankState>,
    /// Every environment's place in its episode when it was written (one
    /// process; a data-parallel run keeps each rank's in its
    /// [`RankState`]): a resumed run rebuilds them and goes on as if never
    /// stopped. Empty in checkpoints written before it was recorded, whose
    /// episodes under way then start afresh.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub slots: Vec<SlotState>,
    /// FNV-1a (hex) of this description without the checksum and of every
    /// tensor ([`verify`]); absent in checkpoints written before it was
    /// recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checksum: Option<String>,
}

/// One rank's place in a data-parallel run: its counters and its
/// sampling stream.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RankState {
    /// The rank's own counters.
    pub counters: Counters,
    /// ChaCha seed, hex.
    pub rng_seed: String,
    /// ChaCha word position.
    pub rng_pos: String,
    /// The rank's environments ([`CheckpointMeta::slots`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub slots: Vec<SlotState>,
}

/// One training environment's place: the episode it runs and every
/// decision applied since that episode's reset. The simulator, the map and
/// the macro-actions are deterministic, so replaying the decisions on a
/// fresh reset gives back the environment bit for bit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SlotState {
    /// The episode's index (what the episode source was asked for).
    pub episode: u64,
    /// The option under way (none at an episode's start).
    pub option: Option<usize>,
    /// The decisions since the reset, in order.
    pub actions: Vec<SlotAction>,
}

/// A decision as the environment received it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum SlotAction {
    /// Option `option` run with the squashed action `a`.
    Option {
        /// 0 navigate, 1 look around.
        option: usize,
        /// The squashed action (JSON keeps every f32 exactly).
        a: Vec<f32>,
    },
    /// The atomic action of this index.
    Atomic(usize),
}

impl RankState {
    /// The state of a rank with `counters` sampling from `rng`, its
    /// environments at `slots`.
    pub fn of(counters: Counters, rng: &Rng, slots: Vec<SlotState>) -> RankState {
        let (seed, pos) = rng.state();
        RankState {
            counters,
            rng_seed: hex(&seed),
            rng_pos: pos.to_string(),
            slots,
        }
    }

    /// Its sampling stream.
    ///
    /// # Errors
    /// A malformed seed or position.
    pub fn rng(&self) -> Result<Rng, TrainError> {
        rng_of(&self.rng_seed, &self.rng_pos)
    }
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|b| format!("{b:02x}")).collect()
}

/// The generator of a seed (64 hex digits) and a word position.
fn rng_of(seed_hex: &str, pos: &str) -> Result<Rng, TrainError> {
    let seed_bytes: Vec<u8> = (0..seed_hex.len() / 2)
        .filter_map(|i| u8::from_str_radix(seed_hex.get(2 * i..2 * i + 2)?, 16).ok())
        .collect();
    let seed: [u8; 32] = seed_bytes
        .try_into()
        .map_err(|_| TrainError::Checkpoint("rng_seed is not 32 hex bytes".into()))?;
    let pos: u128 = pos
        .parse()
        .map_err(|_| TrainError::Checkpoint("rng_pos is not a number".into()))?;
    Ok(Rng::from_state(seed, pos))
}

/// Reads the run description of checkpoint bytes, once [`verify`] has
/// found them whole.
///
/// # Errors
/// Unreadable or damaged bytes, or no (or a malformed) `lexo.run` entry.
pub fn read_checkpoint_meta(bytes: &[u8]) -> Result<CheckpointMeta, TrainError> {
    verify(bytes)?;
    parse_meta(bytes)
}

/// A run's state as safetensors bytes: parameters and batch-norm buffers
/// under their names, Adam's moments as `adam.m.NAME` and `adam.v.NAME`,
/// and in the header (`lexo.run`, JSON) the method, the configuration, the
/// counters, Adam's step and the RNG state.
///
/// # Errors
/// Serialisation failed.
#[allow(clippy::too_many_arguments)] // the checkpoint's parts, each once
pub(crate) fn write(
    store: &ParamStore,
    opt: &Adam,
    rng: &Rng,
    method: Method,
    config: TrainConfig,
    counters: Counters,
    ranks: Vec<RankState>,
    slots: Vec<SlotState>,
) -> Result<Vec<u8>, TrainError> {
    let mut all = store.clone();
    let names: Vec<String> = store.ids().map(|id| store.name(id).to_string()).collect();
    for (i, m, v) in opt.moments() {
        all.add(&format!("adam.m.{}", names[i]), nn::Kind::Buffer, m.clone())?;
        all.add(&format!("adam.v.{}", names[i]), nn::Kind::Buffer, v.clone())?;
    }
    let (seed, pos) = rng.state();
    let mut meta = CheckpointMeta {
        format: FORMAT,
        method,
        config,
        counters,
        adam_t: opt.t,
        rng_seed: hex(&seed),
        rng_pos: pos.to_string(),
        ranks,
        slots,
        checksum: None,
    };
    let header = |meta: &CheckpointMeta| -> Result<_, TrainError> {
        let json =
            serde_json::to_string(meta).map_err(|e| TrainError::Checkpoint(e.to_string()))?;
        Ok(std::collections::HashMap::from([(
            "lexo.run".to_string(),
            json,
        )]))
    };
    // The checksum covers the description without it and every tensor:
    // written once without it, the tensors' bytes are the final file's.
    let plain = all.to_safetensors(Some(header(&meta)?))?;
    meta.checksum = Some(checksum(&plain)?);
    Ok(all.to_safetensors(Some(header(&meta)?))?)
}

/// The checkpoint layout written. 2: the network reads the agent's state
/// and a look-around reaches a full turn before `tanh` saturates
/// ([`crate::oc::NetConfig::state_inputs`], `look_full_at`); a layout-1
/// checkpoint reads as the network it was (neither).
pub const FORMAT: u32 = 2;

/// FNV-1a (64 bits, hex) of checkpoint bytes' run description as written,
/// with its checksum entry left out, and of every tensor's name, dtype,
/// shape and bytes, in name order. The description is hashed as text, so
/// fields added later do not change an older checkpoint's checksum.
fn checksum(bytes: &[u8]) -> Result<String, TrainError> {
    let run = run_json(bytes)?;
    let run = match run.rfind(",\"checksum\":\"") {
        Some(i) => {
            let end = run[i + 13..]
                .find('"')
                .map(|j| i + 13 + j + 1)
                .ok_or_else(|| TrainError::Checkpoint("lexo.run: a checksum cut short".into()))?;
            format!("{}{}", &run[..i], &run[end..])
        }
        None => run,
    };
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| TrainError::Checkpoint(format!("unreadable: {e}")))?;
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |b: &[u8]| {
        for &x in b {
            h = (h ^ u64::from(x)).wrapping_mul(0x100_0000_01b3);
        }
    };
    eat(run.as_bytes());
    let mut tensors = st.tensors();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, v) in tensors {
        eat(name.as_bytes());
        eat(format!("{:?}{:?}", v.dtype(), v.shape()).as_bytes());
        eat(v.data());
    }
    Ok(format!("{h:016x}"))
}

/// The `lexo.run` header entry of checkpoint bytes, as written.
fn run_json(bytes: &[u8]) -> Result<String, TrainError> {
    let mut meta = nn::read_metadata(bytes)?;
    meta.remove("lexo.run").ok_or_else(|| {
        TrainError::Checkpoint("no lexo.run entry in the header (not a training checkpoint)".into())
    })
}

/// The run description of checkpoint bytes, unchecked; an older layout's
/// fields that did not exist yet read as what it did.
fn parse_meta(bytes: &[u8]) -> Result<CheckpointMeta, TrainError> {
    let bad = |e: serde_json::Error| TrainError::Checkpoint(format!("lexo.run: {e}"));
    let mut v: serde_json::Value = serde_json::from_str(&run_json(bytes)?).map_err(bad)?;
    let format = v
        .get("format")
        .and_then(serde_json::Value::as_u64)
        .unwrap_or(0);
    if format > u64::from(FORMAT) {
        return Err(TrainError::Checkpoint(format!(
            "lexo.run: layout {format}, written by a newer lexo (this one reads up to {FORMAT})"
        )));
    }
    if format < 2 {
        if let Some(net) = v.pointer_mut("/config/net").and_then(|n| n.as_object_mut()) {
            net.entry("state_inputs").or_insert(false.into());
            net.entry("look_full_at").or_insert(1.0.into());
        }
    }
    serde_json::from_value(v).map_err(bad)
}

/// Checks that checkpoint bytes are whole: they parse, and the checksum in
/// their run description (where present) matches their contents.
///
/// # Errors
/// Unreadable bytes (cut short, a damaged header), no run description, or
/// contents that do not match the checksum.
pub fn verify(bytes: &[u8]) -> Result<(), TrainError> {
    let Some(want) = parse_meta(bytes)?.checksum else {
        return Ok(());
    };
    let got = checksum(bytes)?;
    if got != want {
        return Err(TrainError::Checkpoint(format!(
            "its contents do not match its checksum ({got} against {want}): the file is damaged"
        )));
    }
    Ok(())
}

/// What [`restore`] gives back besides the parameters it loads.
pub(crate) struct Restored {
    /// Adam with its moments and step.
    pub opt: Adam,
    /// The RNG where the run left it.
    pub rng: Rng,
    /// The counters when it was written.
    pub counters: Counters,
    /// Every rank's state, for a data-parallel run's checkpoint.
    pub ranks: Vec<RankState>,
    /// The environments' places (one process).
    pub slots: Vec<SlotState>,
}

/// Loads a [`write`] of the same method and configuration into `store`.
///
/// # Errors
/// Unreadable bytes (naming the tensor), another method or configuration,
/// or missing tensors.
pub(crate) fn restore(
    bytes: &[u8],
    method: Method,
    config: &TrainConfig,
    store: &mut ParamStore,
    opt_config: nn::AdamConfig,
) -> Result<Restored, TrainError> {
    let meta = read_checkpoint_meta(bytes)?;
    if meta.method != method {
        return Err(TrainError::Checkpoint(format!(
            "it belongs to method {:?}, not {:?}",
            meta.method.name(),
            method.name()
        )));
    }
    if meta.config != *config {
        return Err(TrainError::Checkpoint(
            "it was written with another configuration; resume with the run's own config".into(),
        ));
    }
    let loaded = store.load_safetensors(bytes, "", false)?;
    if loaded.len() != store.len() {
        let missing: Vec<&str> = store
            .ids()
            .map(|id| store.name(id))
            .filter(|n| !loaded.iter().any(|l| l == n))
            .take(3)
            .collect();
        return Err(TrainError::Checkpoint(format!(
            "tensors missing: {}",
            missing.join(", ")
        )));
    }
    let all = nn::read_all(bytes)?;
    let mut opt = Adam::new(opt_config);
    for id in store.ids() {
        let name = store.name(id);
        if let (Some(m), Some(v)) = (
            all.get(&format!("adam.m.{name}")),
            all.get(&format!("adam.v.{name}")),
        ) {
            opt.set_moments(id.index(), m.clone(), v.clone());
        }
    }
    opt.t = meta.adam_t;
    Ok(Restored {
        opt,
        rng: rng_of(&meta.rng_seed, &meta.rng_pos)?,
        counters: meta.counters,
        ranks: meta.ranks,
        slots: meta.slots,
    })
}
