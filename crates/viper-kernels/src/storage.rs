//! Helpers shared by the custom ops: typed views of candle CPU storage.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, DType, Layout, Result, Tensor, WithDType};

/// The contiguous slice of `storage` that `layout` describes; the public functions make their
/// inputs contiguous first, so anything else is an internal error.
pub(crate) fn contiguous_slice<'a, T: WithDType>(
    storage: &'a CpuStorage,
    layout: &Layout,
    what: &str,
) -> Result<&'a [T]> {
    let data = T::cpu_storage_as_slice(storage)?;
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("viper-kernels: {what} must be contiguous"),
    }
}

/// Fails unless both storages hold the same dtype and it is f32 or f64.
pub(crate) fn float_dtype(a: &CpuStorage, b: &CpuStorage, op: &str) -> Result<DType> {
    let (da, db) = (a.dtype(), b.dtype());
    if da != db {
        candle_core::bail!("viper-kernels {op}: dtype mismatch {da:?} vs {db:?}");
    }
    match da {
        DType::F32 | DType::F64 => Ok(da),
        other => {
            candle_core::bail!("viper-kernels {op}: unsupported dtype {other:?} (f32/f64 only)")
        }
    }
}

/// Calls `f` with the contiguous CPU data of `tensors` as `T` slices (`names` label errors):
/// for backward passes that run plain-slice kernels on the op's saved tensors.
pub(crate) fn with_cpu_slices<T: WithDType, R, const N: usize>(
    tensors: [&Tensor; N],
    names: [&str; N],
    f: impl FnOnce([&[T]; N]) -> R,
) -> Result<R> {
    let guards = tensors.map(|t| t.storage_and_layout());
    let mut slices = Vec::with_capacity(N);
    for ((storage, layout), what) in guards.iter().zip(names) {
        let candle_core::Storage::Cpu(cpu) = &**storage else {
            candle_core::bail!("viper-kernels: {what} is not on the CPU")
        };
        slices.push(contiguous_slice::<T>(cpu, layout, what)?);
    }
    let Ok(slices) = <[&[T]; N]>::try_from(slices) else {
        unreachable!("one slice per tensor")
    };
    Ok(f(slices))
}
