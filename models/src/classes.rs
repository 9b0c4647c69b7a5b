//! The class list: id 0 is always the background, objects are numbered from 1 in the order the
//! trainer was given their models. Label maps (8-bit PNG) store these ids.

use serde::{Deserialize, Serialize};

/// The label of pixels that belong to no class (background, distractors, clutter).
pub const BACKGROUND_ID: u8 = 0;

/// Most classes an 8-bit label map can hold besides the background.
pub const MAX_CLASSES: usize = 254;

/// Label value that marks pixels to be ignored by the loss (none are written today; reserved).
pub const IGNORE_ID: u8 = 255;

/// One object class.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassEntry {
    /// 1-based class id (the label value).
    pub id: u8,
    /// Object name (the object model's name).
    pub name: String,
}

/// `classes.json`: the classes, ascending by id, background excluded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassList {
    pub background_id: u8,
    pub classes: Vec<ClassEntry>,
}

impl ClassList {
    /// Classes numbered 1.. in the order of `names`. `None` if there are more than
    /// [`MAX_CLASSES`] or a name repeats.
    pub fn from_names<S: AsRef<str>>(names: &[S]) -> Option<Self> {
        if names.len() > MAX_CLASSES {
            return None;
        }
        let mut classes: Vec<ClassEntry> = Vec::with_capacity(names.len());
        for (i, n) in names.iter().enumerate() {
            if classes.iter().any(|c| c.name == n.as_ref()) {
                return None;
            }
            classes.push(ClassEntry {
                id: (i + 1) as u8,
                name: n.as_ref().to_string(),
            });
        }
        Some(Self {
            background_id: BACKGROUND_ID,
            classes,
        })
    }

    /// The id of the class called `name`.
    pub fn id_of(&self, name: &str) -> Option<u8> {
        self.classes.iter().find(|c| c.name == name).map(|c| c.id)
    }

    /// The name of class `id` (`None` for the background or an unknown id).
    pub fn name_of(&self, id: u8) -> Option<&str> {
        self.classes
            .iter()
            .find(|c| c.id == id)
            .map(|c| c.name.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_follow_the_order_and_names_must_be_unique() {
        let l = ClassList::from_names(&["drill_1", "brush"]).unwrap();
        assert_eq!(l.id_of("drill_1"), Some(1));
        assert_eq!(l.id_of("brush"), Some(2));
        assert_eq!(l.name_of(2), Some("brush"));
        assert_eq!(l.name_of(0), None);
        assert!(ClassList::from_names(&["a", "a"]).is_none());
        let many: Vec<String> = (0..255).map(|i| format!("o{i}")).collect();
        assert!(ClassList::from_names(&many).is_none());
    }
}
