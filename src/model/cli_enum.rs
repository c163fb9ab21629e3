//! [`cli_enum!`]: a unit enum whose variant names users type on the command line and files
//! store (loss, architecture, activation, initialisation). One definition gives clap, serde,
//! `Display`, `FromStr` and `as_str` the same strings, so they cannot drift apart.

/// `cli_enum! { #[doc] pub enum Name("what it is") { Variant = "name", … } parse_error = f }`
/// defines the enum deriving `Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum,
/// serde::Serialize, serde::Deserialize`, with `ALL` (declaration order), `as_str`, `Display`
/// and `FromStr<Err = String>`, whose error is `f(s)`.
macro_rules! cli_enum {
    (
        $(#[$m:meta])*
        pub enum $name:ident {
            $( $(#[$vm:meta])* $variant:ident = $s:literal ),+ $(,)?
        }
        parse_error = $err:expr;
    ) => {
        $(#[$m])*
        #[derive(
            Clone, Copy, Debug, PartialEq, Eq, Hash,
            clap::ValueEnum, serde::Serialize, serde::Deserialize,
        )]
        pub enum $name {
            $(
                $(#[$vm])*
                #[value(name = $s)]
                #[serde(rename = $s)]
                $variant,
            )+
        }

        impl $name {
            /// Every value, in declaration order (the order the CLI lists them).
            pub const ALL: &'static [$name] = &[$($name::$variant),+];

            /// The user-visible name.
            pub const fn as_str(self) -> &'static str {
                match self {
                    $($name::$variant => $s,)+
                }
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl std::str::FromStr for $name {
            type Err = String;
            fn from_str(s: &str) -> Result<$name, String> {
                let err: fn(&str) -> String = $err;
                $name::ALL
                    .iter()
                    .copied()
                    .find(|v| v.as_str() == s)
                    .ok_or_else(|| err(s))
            }
        }
    };
}
pub(crate) use cli_enum;
