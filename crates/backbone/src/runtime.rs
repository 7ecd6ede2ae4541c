//! ONNX Runtime, loaded at run time from the `libonnxruntime.so` that the PyPI `onnxruntime` wheel
//! ships (the `ort` crate's own binary download cannot work offline). One environment per process;
//! sessions are built from graphs emitted in memory.

use anyhow::{anyhow, Context, Result};
use ndarray::{ArrayD, ArrayView4};
use ort::session::{builder::GraphOptimizationLevel, Session};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The ONNX Runtime environment of this process, and the device it was loaded for (one library
/// per process: the GPU build and the CPU build cannot both be loaded).
static ENV: OnceLock<(Device, std::result::Result<ort::environment::Environment, String>)> = OnceLock::new();

/// Where networks run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Device {
    #[default]
    Cpu,
    /// An NVIDIA GPU through ONNX Runtime's CUDA execution provider (the `onnxruntime-gpu`
    /// build, `vpr models fetch --gpu`).
    Cuda,
}

impl std::str::FromStr for Device {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Device> {
        match s.to_ascii_lowercase().as_str() {
            "cpu" => Ok(Device::Cpu),
            "cuda" | "gpu" => Ok(Device::Cuda),
            other => anyhow::bail!("unknown device {other:?} (cpu or cuda)"),
        }
    }
}

static DEVICE: OnceLock<Device> = OnceLock::new();

/// Chooses the device every session of this process uses (`vpr --device`); the first call wins.
pub fn set_device(d: Device) {
    let _ = DEVICE.set(d);
}

/// The device sessions use.
pub fn device() -> Device {
    DEVICE.get().copied().unwrap_or_default()
}

/// The ONNX Runtime library to load: `$VPR_ORT_LIB`, else the copy `vpr models fetch` placed in the
/// vpr home directory (the GPU build, from `vpr models fetch --gpu`, for [`Device::Cuda`]).
pub fn library_path(home: &Path) -> PathBuf {
    if let Ok(p) = std::env::var("VPR_ORT_LIB") {
        return PathBuf::from(p);
    }
    match device() {
        Device::Cpu => home.join("lib").join(crate::store::ORT_LIBRARY_FILE),
        Device::Cuda => home.join("lib").join("gpu").join(crate::store::ORT_LIBRARY_FILE),
    }
}

fn environment(home: &Path) -> Result<&'static ort::environment::Environment> {
    let (dev, env) = ENV.get_or_init(|| (device(), load_environment(home)));
    if *dev != device() {
        anyhow::bail!("ONNX Runtime is already loaded for {dev:?} in this process");
    }
    env.as_ref().map_err(|e| anyhow!("{e}"))
}

fn load_environment(home: &Path) -> std::result::Result<ort::environment::Environment, String> {
    {
        let lib = library_path(home);
        if !lib.exists() {
            return Err(match device() {
                Device::Cpu => format!("ONNX Runtime library not found at {} (run `vpr models fetch`, or set VPR_ORT_LIB)", lib.display()),
                Device::Cuda => format!(
                    "the GPU build of ONNX Runtime is not installed at {} (run `vpr models fetch --gpu`; it needs an NVIDIA driver with CUDA 13 and cuDNN 9 libraries)",
                    lib.display()
                ),
            });
        }
        ort::init_from(&lib)
            .map_err(|e| format!("{}: cannot load ONNX Runtime: {e}", lib.display()))?
            .with_name("vpr")
            .build()
            .map_err(|e| format!("cannot start ONNX Runtime: {e}"))
    }
}

/// Options for a session.
#[derive(Clone, Copy, Debug)]
pub struct SessionOptions {
    /// Threads inside one operator (0 = ONNX Runtime's default, one per core).
    pub threads: usize,
}

impl Default for SessionOptions {
    fn default() -> Self {
        SessionOptions { threads: std::thread::available_parallelism().map_or(2, |n| n.get()) }
    }
}

/// A network ready to run: an ONNX Runtime session over an emitted graph.
pub struct Net {
    session: Session,
    outputs: Vec<String>,
}

impl Net {
    /// Build a session from ONNX bytes.
    pub fn from_onnx(home: &Path, onnx: &[u8], opts: SessionOptions) -> Result<Net> {
        let env = environment(home)?;
        let e = |e: ort::Error<ort::session::builder::SessionBuilder>| anyhow!("ONNX Runtime session: {e}");
        let mut builder = Session::builder(env).context("ONNX Runtime session")?;
        if device() == Device::Cuda {
            builder = builder
                .with_execution_providers([ort::ep::CUDA::default().build().error_on_failure()])
                .map_err(|err| anyhow!("the CUDA execution provider cannot start ({err}): is there an NVIDIA GPU with its driver, CUDA 13 and cuDNN 9 libraries on the library path (e.g. pip install nvidia-cublas nvidia-cudnn-cu13 and add their lib folders to LD_LIBRARY_PATH)?"))?;
        }
        let session = builder
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(e)?
            .with_intra_threads(opts.threads)
            .map_err(e)?
            .with_inter_threads(1)
            .map_err(e)?
            .commit_from_memory(onnx)
            .context("ONNX Runtime rejected the graph")?;
        let outputs = session.outputs().iter().map(|o| o.name().to_string()).collect();
        Ok(Net { session, outputs })
    }

    /// Names of the graph outputs, in order.
    pub fn output_names(&self) -> &[String] {
        &self.outputs
    }

    /// Run a batch (N, C, H, W); returns every output, in [`Net::output_names`] order.
    pub fn run(&mut self, input: ArrayView4<f32>) -> Result<Vec<ArrayD<f32>>> {
        let input = input.as_standard_layout();
        let tensor = ort::value::TensorRef::from_array_view(input.view()).context("input tensor")?;
        let out = self.session.run(ort::inputs![tensor]).context("inference failed")?;
        self.outputs
            .iter()
            .map(|name| {
                let v = out[name.as_str()].try_extract_array::<f32>().context("output tensor")?;
                Ok(v.to_owned())
            })
            .collect()
    }
}
