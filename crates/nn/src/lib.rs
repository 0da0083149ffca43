//! The learning engine: `f32` NCHW tensors, a tape-based reverse-mode autograd
//! with a no-record mode, convolution, batch norm and the other layers,
//! ResNet18 in torchvision's layout, SGD and Adam, and safetensors checkpoints,
//! built on faer's matrix kernels.
//!
//! Status: not yet implemented; see `docs/ARCHITECTURE.md`.
