//! A dense, row-major `f32` tensor.

use std::sync::Mutex;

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

    /// A tensor whose values a kernel is about to write, every one of them:
    /// their values are unspecified (those of a dropped tensor of the same
    /// size, or zeros; NaN in debug builds, so that a value left unwritten
    /// shows in the tests). The layers' outputs and gradients have the same
    /// sizes in every update, and zeroing fresh ones each time cost about 5 %
    /// of a bf16 update (memset and page faults).
    pub fn for_overwrite(dims: &[usize]) -> Self {
        let len = dims.iter().product();
        #[allow(unused_mut)]
        let mut data = recycled(len).unwrap_or_else(|| vec![0.0; len]);
        #[cfg(debug_assertions)]
        data.fill(f32::NAN);
        Self {
            dims: dims.to_vec(),
            data,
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
    pub fn into_vec(mut self) -> Vec<f32> {
        std::mem::take(&mut self.data)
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

impl Drop for Tensor {
    fn drop(&mut self) {
        recycle(std::mem::take(&mut self.data));
    }
}

/// Buffers of dropped tensors, kept for [`Tensor::for_overwrite`]: only of
/// sizes it has asked for (the layers' outputs), the most recent first, at
/// most [`KEPT_VALUES`] values in all.
struct Pool {
    wanted: Vec<usize>,
    kept: Vec<Vec<f32>>,
}

static POOL: Mutex<Pool> = Mutex::new(Pool {
    wanted: Vec::new(),
    kept: Vec::new(),
});

/// Values kept at most (256 MiB): several times what one update drops.
const KEPT_VALUES: usize = 1 << 26;
/// Sizes remembered at most (the layers' outputs at a few batch sizes).
const WANTED: usize = 256;
/// Tensors smaller than this are cheap to zero and are not kept.
const MIN_LEN: usize = 1 << 14;

fn recycled(len: usize) -> Option<Vec<f32>> {
    if len < MIN_LEN {
        return None;
    }
    let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
    if !pool.wanted.contains(&len) && pool.wanted.len() < WANTED {
        pool.wanted.push(len);
    }
    let i = pool.kept.iter().rposition(|b| b.len() == len)?;
    Some(pool.kept.remove(i))
}

fn recycle(data: Vec<f32>) {
    if data.len() < MIN_LEN {
        return;
    }
    let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
    if pool.wanted.contains(&data.len()) {
        pool.kept.push(data);
        let mut total: usize = pool.kept.iter().map(Vec::len).sum();
        while total > KEPT_VALUES {
            total -= pool.kept.remove(0).len();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dropped_buffer_is_handed_to_the_next_tensor_of_its_size() {
        // A size no other test uses: the pool is shared between threads.
        let dims = [3, 7, 1009];
        let first = Tensor::for_overwrite(&dims);
        assert_eq!(first.len(), 3 * 7 * 1009);
        let at = first.data().as_ptr();
        drop(first);
        let second = Tensor::for_overwrite(&dims);
        assert_eq!(second.data().as_ptr(), at, "the buffer was recycled");
        // Tensors of sizes nobody asked to overwrite are not kept.
        let other = Tensor::zeros(&[5, 5, 1009]);
        drop(other);
        assert!(recycled(5 * 5 * 1009).is_none());
        // Small ones are never kept.
        assert!(recycled(10).is_none());
    }
}
