//! Closed sets of named values (formats, strategies, resampling kernels...): one spelling
//! each, shared by the command line, the JSON output and the gallery's stored parameters.

/// A value out of a small closed set, each with one name.
pub trait Named: Copy + 'static {
    /// Every value, in the order help texts list them.
    const ALL: &'static [Self];

    /// The value's name.
    fn name(self) -> &'static str;

    /// The value called `s`.
    fn from_name(s: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|v| v.name() == s)
    }
}

/// Implements [`Named`], `Display`, and serde (de)serialisation as the name.
#[macro_export]
macro_rules! named_enum {
    ($t:ty { $($v:ident => $n:literal),+ $(,)? }) => {
        impl $crate::named::Named for $t {
            const ALL: &'static [Self] = &[$(<$t>::$v),+];
            fn name(self) -> &'static str {
                match self { $(<$t>::$v => $n),+ }
            }
        }
        impl serde::Serialize for $t {
            fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
                s.serialize_str($crate::named::Named::name(*self))
            }
        }
        impl<'de> serde::Deserialize<'de> for $t {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
                let s = <std::borrow::Cow<'de, str> as serde::Deserialize>::deserialize(d)?;
                <$t as $crate::named::Named>::from_name(&s).ok_or_else(|| {
                    serde::de::Error::custom(format!("unknown value '{s}'"))
                })
            }
        }
        impl std::fmt::Display for $t {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.pad($crate::named::Named::name(*self))
            }
        }
    };
}
