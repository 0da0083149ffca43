//! Layers with their parameters under PyTorch's names, and the networks
//! built from them: torchvision's ResNet18 and the paper's map encoder.

mod layers;
mod map_encoder;
mod resnet;

pub use layers::{BatchNorm2d, Conv2d, Init, Linear};
pub use map_encoder::{MapEncoder, MapEncoderConfig};
pub use resnet::ResNet18;
