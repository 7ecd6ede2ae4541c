//! ONNX Runtime, loaded at run time from the `libonnxruntime.so` that the PyPI `onnxruntime` wheel
//! ships (the `ort` crate's own binary download cannot work offline). One environment per process;
//! sessions are built from graphs emitted in memory.

use anyhow::{anyhow, Context, Result};
use ndarray::{ArrayD, ArrayView4};
use ort::session::{builder::GraphOptimizationLevel, Session};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

static ENV: OnceLock<std::result::Result<ort::environment::Environment, String>> = OnceLock::new();

/// The ONNX Runtime library to load: `$VPR_ORT_LIB`, else the copy `vpr models fetch` placed in the
/// vpr home directory.
pub fn library_path(home: &Path) -> PathBuf {
    if let Ok(p) = std::env::var("VPR_ORT_LIB") {
        return PathBuf::from(p);
    }
    home.join("lib").join(crate::store::ORT_LIBRARY_FILE)
}

fn environment(home: &Path) -> Result<&'static ort::environment::Environment> {
    let env = ENV.get_or_init(|| {
        let lib = library_path(home);
        if !lib.exists() {
            return Err(format!(
                "ONNX Runtime library not found at {} (run `vpr models fetch`, or set VPR_ORT_LIB)",
                lib.display()
            ));
        }
        ort::init_from(&lib)
            .map_err(|e| format!("{}: cannot load ONNX Runtime: {e}", lib.display()))?
            .with_name("vpr")
            .build()
            .map_err(|e| format!("cannot start ONNX Runtime: {e}"))
    });
    env.as_ref().map_err(|e| anyhow!("{e}"))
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
        let session = Session::builder(env)
            .context("ONNX Runtime session")?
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
