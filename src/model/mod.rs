//! Networks: torchvision-compatible ResNets and the PoseNet head.

pub(crate) mod cli_enum;
pub mod init;
pub mod posenet;
pub mod resnet;

pub use init::Init;
pub use posenet::{Activation, PoseNet, PoseNetConfig};
pub use resnet::{Arch, BasicBlock, ResNet};

#[cfg(test)]
mod tests {
    use super::*;
    use std::fmt::Debug;
    use std::str::FromStr;

    /// `as_str`, `Display`, `FromStr`, serde and clap all agree on `name`.
    fn agrees<T>(v: T, name: &str)
    where
        T: Copy + Debug + PartialEq + std::fmt::Display + FromStr<Err = String>,
        T: clap::ValueEnum + serde::Serialize + serde::de::DeserializeOwned,
    {
        assert_eq!(v.to_string(), name);
        assert_eq!(name.parse::<T>(), Ok(v));
        let json = serde_json::to_string(&v).unwrap();
        assert_eq!(json, format!("\"{name}\""));
        assert_eq!(serde_json::from_str::<T>(&json).unwrap(), v);
        assert_eq!(<T as clap::ValueEnum>::from_str(name, false), Ok(v));
    }

    #[test]
    fn enum_names_are_the_user_visible_ones() {
        for &a in Arch::ALL {
            agrees(a, a.as_str());
            assert_eq!(a.name(), a.as_str());
        }
        assert_eq!(
            Arch::ALL.iter().map(|a| a.as_str()).collect::<Vec<_>>(),
            ["resnet18", "resnet34"]
        );
        for &a in Activation::ALL {
            agrees(a, a.as_str());
        }
        assert_eq!(
            Activation::ALL
                .iter()
                .map(|a| a.as_str())
                .collect::<Vec<_>>(),
            ["relu", "tanh"]
        );
        for &i in Init::ALL {
            agrees(i, i.as_str());
            assert_eq!(Init::parse(i.as_str()), Ok(i));
        }
        assert_eq!(Init::NAMES, ["torchvision", "reference"]);
        assert_eq!(
            Arch::parse("resnet50").unwrap_err(),
            "unknown architecture \"resnet50\" (expected resnet18 or resnet34)"
        );
        assert_eq!(
            Init::parse("xavier").unwrap_err(),
            "unknown initialisation \"xavier\" (expected torchvision or reference)"
        );
        assert!("gelu".parse::<Activation>().is_err());
    }
}
