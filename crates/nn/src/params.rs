//! Parameters and buffers under PyTorch's dotted names, their gradients, and
//! safetensors (de)serialisation.

use std::collections::HashMap;

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

use crate::{NnError, Tensor};

/// Index of an entry of a [`ParamStore`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ParamId(pub(crate) usize);

impl ParamId {
    /// Position in the store.
    pub fn index(self) -> usize {
        self.0
    }
}

/// What an entry is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// Trained by the optimiser; has a gradient.
    Param,
    /// State that is saved but not trained (batch-norm running statistics).
    Buffer,
    /// An integer counter saved as `I64` (`num_batches_tracked`).
    Counter,
}

#[derive(Clone, Debug)]
struct Entry {
    name: String,
    kind: Kind,
    value: Tensor,
}

/// Named parameters and buffers in creation order.
#[derive(Clone, Debug, Default)]
pub struct ParamStore {
    entries: Vec<Entry>,
    index: HashMap<String, usize>,
}

impl ParamStore {
    /// An empty store.
    pub fn new() -> ParamStore {
        ParamStore::default()
    }

    /// Adds an entry.
    ///
    /// # Errors
    /// The name is taken.
    pub fn add(&mut self, name: &str, kind: Kind, value: Tensor) -> Result<ParamId, NnError> {
        if self.index.contains_key(name) {
            return Err(NnError::Param {
                name: name.into(),
                what: "defined twice".into(),
            });
        }
        let id = self.entries.len();
        self.entries.push(Entry {
            name: name.into(),
            kind,
            value,
        });
        self.index.insert(name.into(), id);
        Ok(ParamId(id))
    }

    /// Number of entries.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether there is no entry.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The id of `name`.
    pub fn id(&self, name: &str) -> Option<ParamId> {
        self.index.get(name).map(|&i| ParamId(i))
    }

    /// All ids in creation order.
    pub fn ids(&self) -> impl Iterator<Item = ParamId> + '_ {
        (0..self.entries.len()).map(ParamId)
    }

    /// The name of `id`.
    pub fn name(&self, id: ParamId) -> &str {
        &self.entries[id.0].name
    }

    /// The kind of `id`.
    pub fn kind(&self, id: ParamId) -> Kind {
        self.entries[id.0].kind
    }

    /// The value of `id`.
    pub fn get(&self, id: ParamId) -> &Tensor {
        &self.entries[id.0].value
    }

    /// The value of `id`, mutable.
    pub fn get_mut(&mut self, id: ParamId) -> &mut Tensor {
        &mut self.entries[id.0].value
    }

    /// The value of `name`.
    pub fn by_name(&self, name: &str) -> Option<&Tensor> {
        self.id(name).map(|id| self.get(id))
    }

    /// Number of trainable scalars.
    pub fn num_trainable(&self) -> usize {
        self.entries
            .iter()
            .filter(|e| e.kind == Kind::Param)
            .map(|e| e.value.numel())
            .sum()
    }

    /// Serialises every entry (parameters, buffers, counters) as
    /// safetensors bytes, with `metadata` in the header.
    ///
    /// # Errors
    /// Serialisation failed (cannot happen for well-formed tensors).
    pub fn to_safetensors(
        &self,
        metadata: Option<HashMap<String, String>>,
    ) -> Result<Vec<u8>, NnError> {
        let bytes: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = self
            .entries
            .iter()
            .map(|e| match e.kind {
                Kind::Counter => (
                    e.name.clone(),
                    Dtype::I64,
                    e.value.shape().to_vec(),
                    e.value
                        .data()
                        .iter()
                        .flat_map(|&v| (v as i64).to_le_bytes())
                        .collect(),
                ),
                _ => (
                    e.name.clone(),
                    Dtype::F32,
                    e.value.shape().to_vec(),
                    e.value
                        .data()
                        .iter()
                        .flat_map(|v| v.to_le_bytes())
                        .collect(),
                ),
            })
            .collect();
        let views = bytes
            .iter()
            .map(|(n, d, s, b)| {
                TensorView::new(*d, s.clone(), b)
                    .map(|v| (n.as_str(), v))
                    .map_err(|e| NnError::SafeTensors {
                        tensor: Some(n.clone()),
                        what: e.to_string(),
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        safetensors::serialize(views, metadata).map_err(|e| NnError::SafeTensors {
            tensor: None,
            what: e.to_string(),
        })
    }

    /// Loads entries by name from safetensors bytes. With `strict`, every
    /// entry of the store must be present and every tensor of the file must
    /// be an entry; otherwise missing entries keep their values and extra
    /// tensors are ignored. Shapes must match. `prefix` is prepended to
    /// the store's names when looking them up in the file (e.g. `"w."`);
    /// tensors outside the prefix are not looked at.
    /// Returns the names loaded.
    ///
    /// # Errors
    /// Unreadable bytes (truncated, bad header), a tensor whose shape or
    /// dtype does not fit, a missing or extra tensor under `strict`; the
    /// error names the tensor.
    pub fn load_safetensors(
        &mut self,
        bytes: &[u8],
        prefix: &str,
        strict: bool,
    ) -> Result<Vec<String>, NnError> {
        let st = SafeTensors::deserialize(bytes).map_err(|e| unreadable(bytes, &e))?;
        let mut loaded = Vec::new();
        for e in &mut self.entries {
            let key = format!("{prefix}{}", e.name);
            let view = match st.tensor(&key) {
                Ok(v) => v,
                Err(_) if !strict => continue,
                Err(_) => {
                    return Err(NnError::SafeTensors {
                        tensor: Some(key),
                        what: "missing from the file".into(),
                    })
                }
            };
            let t = read_view(&key, &view)?;
            if t.shape() != e.value.shape() {
                return Err(NnError::SafeTensors {
                    tensor: Some(key),
                    what: format!(
                        "shape {:?} in the file, the model needs {:?}",
                        t.shape(),
                        e.value.shape()
                    ),
                });
            }
            e.value = t;
            loaded.push(key);
        }
        if strict {
            for (name, _) in st.tensors() {
                // Under a prefix, the file may hold other things beside.
                let Some(rest) = name.strip_prefix(prefix) else {
                    continue;
                };
                if !self.index.contains_key(rest) {
                    return Err(NnError::SafeTensors {
                        tensor: Some(name),
                        what: "not a parameter or buffer of the model".into(),
                    });
                }
            }
        }
        Ok(loaded)
    }
}

/// Explains why safetensors bytes do not parse, naming the tensor when one
/// is to blame (a truncated file cuts the data of its last tensors).
fn unreadable(bytes: &[u8], e: &safetensors::SafeTensorError) -> NnError {
    let generic = NnError::SafeTensors {
        tensor: None,
        what: e.to_string(),
    };
    let Some(n) = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as usize)
    else {
        return NnError::SafeTensors {
            tensor: None,
            what: format!("{} bytes: too short for a safetensors header", bytes.len()),
        };
    };
    let Some(header) = n.checked_add(8).and_then(|end| bytes.get(8..end)) else {
        return NnError::SafeTensors {
            tensor: None,
            what: format!(
                "header of {n} bytes announced, the file has {} (truncated?)",
                bytes.len()
            ),
        };
    };
    let Ok(serde_json::Value::Object(map)) = serde_json::from_slice::<serde_json::Value>(header)
    else {
        return generic;
    };
    let data_len = bytes.len() - 8 - n;
    let mut cut: Vec<(u64, u64, &String)> = map
        .iter()
        .filter(|(k, _)| k.as_str() != "__metadata__")
        .filter_map(|(k, v)| {
            let o = v.get("data_offsets")?.as_array()?;
            Some((o.first()?.as_u64()?, o.get(1)?.as_u64()?, k))
        })
        .filter(|&(_, end, _)| end > data_len as u64)
        .collect();
    cut.sort();
    match cut.first() {
        Some(&(start, end, name)) => NnError::SafeTensors {
            tensor: Some(name.clone()),
            what: format!("its data spans bytes {start}..{end} but the file holds {data_len} bytes of data (truncated?)"),
        },
        None => generic,
    }
}

/// Reads one tensor of a safetensors file as `f32` (F32, F64, F16, BF16,
/// I64, I32 are converted).
///
/// # Errors
/// An unsupported dtype; the error names the tensor.
pub fn read_view(name: &str, view: &TensorView<'_>) -> Result<Tensor, NnError> {
    let b = view.data();
    let data: Vec<f32> = match view.dtype() {
        Dtype::F32 => b
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::F64 => b
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
            .collect(),
        Dtype::I64 => b
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
            .collect(),
        Dtype::I32 => b
            .chunks_exact(4)
            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32)
            .collect(),
        Dtype::BF16 => b
            .chunks_exact(2)
            .map(|c| f32::from_bits(u32::from(u16::from_le_bytes([c[0], c[1]])) << 16))
            .collect(),
        Dtype::F16 => b
            .chunks_exact(2)
            .map(|c| f16_to_f32(u16::from_le_bytes([c[0], c[1]])))
            .collect(),
        other => {
            return Err(NnError::SafeTensors {
                tensor: Some(name.into()),
                what: format!("dtype {other:?} is not supported"),
            })
        }
    };
    Tensor::new(view.shape(), data).map_err(|e| NnError::SafeTensors {
        tensor: Some(name.into()),
        what: e.to_string(),
    })
}

fn f16_to_f32(h: u16) -> f32 {
    let sign = u32::from(h >> 15) << 31;
    let exp = (h >> 10) & 0x1f;
    let man = u32::from(h & 0x3ff);
    let bits = match exp {
        0 if man == 0 => sign,
        0 => {
            // Subnormal: normalise.
            let mut e = 127 - 15 + 1;
            let mut m = man;
            while m & 0x400 == 0 {
                m <<= 1;
                e -= 1;
            }
            sign | ((e as u32) << 23) | ((m & 0x3ff) << 13)
        }
        0x1f => sign | 0x7f80_0000 | (man << 13),
        _ => sign | ((u32::from(exp) + 127 - 15) << 23) | (man << 13),
    };
    f32::from_bits(bits)
}

/// Reads every tensor of safetensors bytes as `f32`, by name.
///
/// # Errors
/// Unreadable bytes or an unsupported dtype.
pub fn read_all(bytes: &[u8]) -> Result<HashMap<String, Tensor>, NnError> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| unreadable(bytes, &e))?;
    st.tensors()
        .into_iter()
        .map(|(n, v)| read_view(&n, &v).map(|t| (n, t)))
        .collect()
}

/// The stored precision of every tensor of safetensors bytes, by name
/// (`"F32"`, `"F64"`, ...; [`read_all`] converts them all to `f32`).
///
/// # Errors
/// Unreadable bytes.
pub fn read_dtypes(bytes: &[u8]) -> Result<HashMap<String, String>, NnError> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| unreadable(bytes, &e))?;
    Ok(st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, format!("{:?}", v.dtype())))
        .collect())
}

/// The string metadata in a safetensors header (empty when there is none).
///
/// # Errors
/// Unreadable bytes.
pub fn read_metadata(bytes: &[u8]) -> Result<HashMap<String, String>, NnError> {
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| unreadable(bytes, &e))?;
    Ok(meta.metadata().clone().unwrap_or_default())
}

/// Gradients of the trainable entries of a store, by [`ParamId`]; reused
/// from step to step.
#[derive(Clone, Debug, Default)]
pub struct Grads {
    g: Vec<Option<Tensor>>,
    /// Per slot of `g`: [`Grads::zero`] cleared it and no backward pass has
    /// written it since (its buffer holds stale values, which nothing reads).
    cleared: Vec<bool>,
}

impl Grads {
    /// Empty gradients.
    pub fn new() -> Grads {
        Grads::default()
    }

    /// The gradient of `id`, when one was computed (since the last
    /// [`Grads::zero`], which a backward pass then turns into zeros where
    /// it did not reach).
    pub fn get(&self, id: ParamId) -> Option<&Tensor> {
        if self.cleared.get(id.0).copied().unwrap_or(false) {
            return None;
        }
        self.g.get(id.0).and_then(Option::as_ref)
    }

    /// Sets every gradient to zero, keeping the buffers. Nothing is
    /// written: the next backward pass stores each gradient it reaches in
    /// place of the old one (rather than adding it to zeros) and fills the
    /// rest with zeros. Until then the cleared gradients read as none.
    pub fn zero(&mut self) {
        self.cleared.clear();
        self.cleared.resize(self.g.len(), true);
    }

    /// All gradients, mutable (not the cleared ones a backward pass has
    /// not reached yet).
    pub fn iter_mut(&mut self) -> impl Iterator<Item = &mut Tensor> {
        self.g
            .iter_mut()
            .zip(&self.cleared)
            .filter(|(_, &cleared)| !cleared)
            .filter_map(|(t, _)| t.as_mut())
    }

    /// Adds `gy` to the gradient of `id`, or makes it the gradient when
    /// there is none yet or it was cleared. Returns the buffer left over
    /// (`gy` itself, or the cleared gradient it replaced), for reuse.
    pub(crate) fn accumulate(&mut self, id: ParamId, gy: Tensor) -> Option<Tensor> {
        if self.g.len() <= id.0 {
            self.g.resize(id.0 + 1, None);
            self.cleared.resize(id.0 + 1, false);
        }
        let cleared = std::mem::take(&mut self.cleared[id.0]);
        match &mut self.g[id.0] {
            Some(t) if !cleared && t.shape() == gy.shape() => {
                crate::kernels::zip2(t.data_mut(), gy.data(), |a, b| *a += b);
                Some(gy)
            }
            slot => slot.replace(gy),
        }
    }

    /// Fills the gradients still cleared after a backward pass (those it
    /// did not reach) with zeros.
    pub(crate) fn settle(&mut self) {
        for (t, c) in self.g.iter_mut().zip(&mut self.cleared) {
            if std::mem::take(c) {
                if let Some(t) = t {
                    crate::kernels::for_chunks(t.data_mut(), 1 << 16, |_, c| c.fill(0.0));
                }
            }
        }
    }
}
