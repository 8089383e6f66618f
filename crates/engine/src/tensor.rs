//! A dense, row-major `f32` tensor.

use crate::EngineError;

/// A dense row-major `f32` tensor: a list of dimensions and the values.
///
/// What the dimensions mean (NCHW, NHWC, …) is a contract of the layer that
/// consumes the tensor; each layer documents it.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    dims: Vec<usize>,
    data: Vec<f32>,
}

impl Tensor {
    /// A tensor of zeros.
    pub fn zeros(dims: &[usize]) -> Self {
        Self {
            dims: dims.to_vec(),
            data: vec![0.0; dims.iter().product()],
        }
    }

    /// A tensor from values; fails when their count does not match `dims`.
    pub fn from_vec(dims: &[usize], data: Vec<f32>) -> Result<Self, EngineError> {
        let want: usize = dims.iter().product();
        if want != data.len() {
            return Err(EngineError::Shape(format!(
                "{} values cannot fill a tensor of shape {:?} ({} values)",
                data.len(),
                dims,
                want
            )));
        }
        Ok(Self {
            dims: dims.to_vec(),
            data,
        })
    }

    /// The dimensions.
    pub fn dims(&self) -> &[usize] {
        &self.dims
    }

    /// Number of values.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// Whether the tensor holds no values.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The values, row-major.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// The values, row-major, mutable.
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    /// Takes the values out.
    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }

    /// Same values under new dimensions of the same total size.
    pub fn reshape(mut self, dims: &[usize]) -> Result<Self, EngineError> {
        if dims.iter().product::<usize>() != self.data.len() {
            return Err(EngineError::Shape(format!(
                "cannot reshape {:?} into {:?}",
                self.dims, dims
            )));
        }
        self.dims = dims.to_vec();
        Ok(self)
    }

    /// Sets every value to zero.
    pub fn fill_zero(&mut self) {
        self.data.iter_mut().for_each(|v| *v = 0.0);
    }

    /// The values of sample `n` of a batch (first dimension).
    pub fn sample(&self, n: usize) -> &[f32] {
        let per = self.data.len() / self.dims[0].max(1);
        &self.data[n * per..(n + 1) * per]
    }
}
