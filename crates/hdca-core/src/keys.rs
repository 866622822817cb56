//! Settings declared once. Every config key is a field of a section struct written with
//! [`section!`](crate::section): its type, its default and its doc sit on the one line that
//! declares it. The macro writes the struct, its `Default`, and a table of its keys
//! ([`Section::KEYS`]), from which the run layer checks config files for unknown keys, writes
//! complete configs, lists the keys (`hdca-farm config --explain`) and names the keys a method
//! does not read.

/// One declared key.
#[derive(Clone, Copy, Debug)]
pub struct Key {
    /// The field's name as Rust spells it (snake_case; config files write it in kebab-case).
    pub field: &'static str,
    /// Its type as declared.
    pub ty: &'static str,
    /// Its doc comment, one line per doc line.
    pub doc: &'static str,
    /// The keys of a nested section, when the field is one.
    pub section: Option<&'static [Key]>,
    /// Derived by the run from other settings: no config file sets it.
    pub derived: bool,
}

impl Key {
    /// The first sentence of the doc (a one-line summary).
    pub fn summary(&self) -> String {
        let text = self.doc.split_whitespace().collect::<Vec<_>>().join(" ");
        match text.find(". ") {
            Some(i) => text[..=i].to_string(),
            None => text,
        }
    }

    /// The declared type without the spaces `stringify!` puts between tokens.
    pub fn type_name(&self) -> String {
        self.ty.replace(' ', "")
    }
}

/// A struct of settings declared with [`section!`](crate::section).
pub trait Section: Default {
    /// Its keys in declaration order.
    const KEYS: &'static [Key];
}

/// Declare a section of settings: a struct whose every field carries its default after `=`. A
/// field marked `@nested` is a section of its own (its type implements [`Section`]); one marked
/// `@derived` is set by the run, not by a config file. Doc comments come first, then any
/// `#[serde(...)]` attributes, then the mark.
///
/// ```
/// hdca_core::section! {
///     #[derive(Clone, Debug, PartialEq)]
///     pub struct Demo {
///         /// How many.
///         pub count: usize = 3,
///     }
/// }
/// use hdca_core::keys::Section;
/// assert_eq!(Demo::default().count, 3);
/// assert_eq!(Demo::KEYS[0].field, "count");
/// ```
#[macro_export]
macro_rules! section {
    (
        $(#[$sattr:meta])*
        $vis:vis struct $name:ident {
            $(
                $(#[doc = $doc:literal])*
                $(#[serde($($serde:tt)*)])*
                $(@$kind:ident)?
                $fvis:vis $field:ident : $ty:ty = $default:expr
            ),* $(,)?
        }
    ) => {
        $(#[$sattr])*
        $vis struct $name {
            $(
                $(#[doc = $doc])*
                $(#[serde($($serde)*)])*
                $fvis $field: $ty,
            )*
        }

        impl ::core::default::Default for $name {
            fn default() -> Self {
                Self { $($field: $default,)* }
            }
        }

        impl $crate::keys::Section for $name {
            const KEYS: &'static [$crate::keys::Key] = &[
                $($crate::keys::Key {
                    field: stringify!($field),
                    ty: stringify!($ty),
                    doc: concat!($($doc, "\n",)*),
                    section: $crate::section!(@sub [$($kind)?] $ty),
                    derived: $crate::section!(@derived [$($kind)?]),
                },)*
            ];
        }
    };
    (@sub [nested] $ty:ty) => { Some(<$ty as $crate::keys::Section>::KEYS) };
    (@sub [$($kind:ident)?] $ty:ty) => { None };
    (@derived [derived]) => { true };
    (@derived [$($kind:ident)?]) => { false };
}

/// Deserialize an iteration count where 0 means "never" (so that a config layer can switch off
/// a default set below it) as `None`; `null` (a state's JSON) is `None` too.
pub fn zero_is_none<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<u64>, D::Error> {
    use serde::Deserialize;
    Ok(Option::<u64>::deserialize(d)?.filter(|&n| n > 0))
}
