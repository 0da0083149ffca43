//! Dense `f32` tensors, row-major (NCHW for images).

use crate::NnError;

/// A dense row-major `f32` tensor. A shape of `[]` is a scalar.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Tensor {
    shape: Vec<usize>,
    data: Vec<f32>,
}

impl Tensor {
    /// A tensor of `shape` holding `data` (row-major).
    ///
    /// # Errors
    /// `data.len()` is not the product of `shape`.
    pub fn new(shape: &[usize], data: Vec<f32>) -> Result<Tensor, NnError> {
        let n: usize = shape.iter().product();
        if n != data.len() {
            return Err(NnError::Data {
                what: "tensor",
                shape: shape.to_vec(),
                len: data.len(),
            });
        }
        Ok(Tensor {
            shape: shape.to_vec(),
            data,
        })
    }

    /// Zeros of `shape`.
    pub fn zeros(shape: &[usize]) -> Tensor {
        Tensor::full(shape, 0.0)
    }

    /// `shape` filled with `v`.
    pub fn full(shape: &[usize], v: f32) -> Tensor {
        Tensor {
            shape: shape.to_vec(),
            data: vec![v; shape.iter().product()],
        }
    }

    /// A scalar.
    pub fn scalar(v: f32) -> Tensor {
        Tensor {
            shape: Vec::new(),
            data: vec![v],
        }
    }

    /// Builds from a reused buffer (resized, contents unspecified beyond
    /// what the caller writes).
    pub(crate) fn from_buffer(shape: &[usize], mut data: Vec<f32>, fill: f32) -> Tensor {
        let n = shape.iter().product();
        data.clear();
        data.resize(n, fill);
        Tensor {
            shape: shape.to_vec(),
            data,
        }
    }

    /// Builds from a reused buffer whose stale contents the caller
    /// overwrites (only a missing tail is zeroed).
    pub(crate) fn from_buffer_dirty(shape: &[usize], mut data: Vec<f32>) -> Tensor {
        let n = shape.iter().product();
        if data.len() >= n {
            data.truncate(n);
        } else {
            data.resize(n, 0.0);
        }
        Tensor {
            shape: shape.to_vec(),
            data,
        }
    }

    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.data.len()
    }

    /// The values, row-major.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// The values, row-major, mutable.
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    /// The buffer.
    pub fn into_data(self) -> Vec<f32> {
        self.data
    }

    /// The single value of a one-element tensor.
    ///
    /// # Errors
    /// More than one element.
    pub fn item(&self) -> Result<f32, NnError> {
        match self.data.as_slice() {
            [v] => Ok(*v),
            _ => Err(NnError::Shape {
                op: "item",
                detail: "expected one element".into(),
                a: self.shape.clone(),
                b: vec![],
            }),
        }
    }

    /// The same values under another shape.
    ///
    /// # Errors
    /// The element counts differ.
    pub fn reshaped(mut self, shape: &[usize]) -> Result<Tensor, NnError> {
        if shape.iter().product::<usize>() != self.data.len() {
            return Err(NnError::Shape {
                op: "reshape",
                detail: "element counts differ".into(),
                a: self.shape,
                b: shape.to_vec(),
            });
        }
        self.shape = shape.to_vec();
        Ok(self)
    }

    /// Largest absolute value (0 for an empty tensor).
    pub fn max_abs(&self) -> f32 {
        self.data.iter().fold(0.0f32, |m, v| m.max(v.abs()))
    }

    /// Largest absolute difference to `other` (shapes must match).
    ///
    /// # Errors
    /// Different shapes.
    pub fn max_abs_diff(&self, other: &Tensor) -> Result<f32, NnError> {
        if self.shape != other.shape {
            return Err(NnError::Shape {
                op: "max_abs_diff",
                detail: "shapes differ".into(),
                a: self.shape.clone(),
                b: other.shape.clone(),
            });
        }
        Ok(self
            .data
            .iter()
            .zip(&other.data)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs())))
    }
}
