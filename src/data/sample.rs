//! What every layout reader yields: [`Sample`]s of a [`Split`].

use std::path::PathBuf;

use crate::Pose;

/// Which part of a scene to read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Split {
    Train,
    Test,
}

impl Split {
    /// The 7-Scenes split file: `TrainSplit.txt` / `TestSplit.txt`.
    pub fn file_name(self) -> &'static str {
        match self {
            Split::Train => "TrainSplit.txt",
            Split::Test => "TestSplit.txt",
        }
    }

    /// `train` / `test`, as messages and the other layouts' file names use it.
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Test => "test",
        }
    }
}

/// One frame: where its image is and its ground-truth camera-to-world pose.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub image: PathBuf,
    pub pose: Pose,
    /// The scene folder's name (`chess`, `KingsCollege`, …).
    pub scene: String,
    /// The recording the frame belongs to: 7-Scenes `seq-03` → 3, Cambridge `seq3/…` → 3, a
    /// COLMAP image in `images/<folder>/` → that folder's number (1 for images directly in
    /// `images/`).
    pub seq: u32,
    /// 7-Scenes: the number in `frame-000042` (42); the other layouts: the frame's position in
    /// its recording, by image name (0, 1, …).
    pub frame: u32,
}

/// `(recording, frame)` of images named `names` (relative paths, sorted): the recording is the
/// number in the name of the image's first folder (`seq3/…` → 3; 1-based positions of the
/// folders by name when their numbers are missing or repeat; images in no folder are recording
/// 1, or 0 beside images in folders), the
/// frame the image's position among its recording's images.
pub(crate) fn recordings(names: &[&str]) -> Vec<(u32, u32)> {
    let folder = |n: &str| n.split_once('/').map(|(f, _)| f.to_string());
    let mut folders: Vec<String> = names.iter().filter_map(|n| folder(n)).collect();
    folders.sort();
    folders.dedup();
    let number = |f: &str| -> Option<u32> {
        let digits: String = f.chars().rev().take_while(|c| c.is_ascii_digit()).collect();
        let digits: String = digits.chars().rev().collect();
        digits.parse().ok()
    };
    let mut numbers: Vec<Option<u32>> = folders.iter().map(|f| number(f)).collect();
    let mut uniq: Vec<u32> = numbers.iter().flatten().copied().collect();
    uniq.sort_unstable();
    uniq.dedup();
    if uniq.len() != folders.len() || uniq.contains(&0) {
        numbers = (1..=folders.len() as u32).map(Some).collect();
    }
    let mut next_frame: std::collections::HashMap<u32, u32> = Default::default();
    names
        .iter()
        .map(|n| {
            let seq = match folder(n) {
                Some(f) => {
                    numbers[folders.binary_search(&f).expect("folder listed")].expect("numbered")
                }
                // Beside numbered folders, loose images are recording 0.
                None => u32::from(folders.is_empty()),
            };
            let f = next_frame.entry(seq).or_insert(0);
            *f += 1;
            (seq, *f - 1)
        })
        .collect()
}

/// The samples of one scene's images, given as `(name relative to the scene's image folder,
/// file, pose)`: recordings and frames from the names ([`recordings`]), sorted by recording
/// number, then name (as numbers: `seq10/` after `seq2/`).
pub(crate) fn samples_by_name(
    scene: &str,
    mut images: Vec<(String, PathBuf, Pose)>,
) -> Vec<Sample> {
    images.sort_by(|a, b| a.0.cmp(&b.0));
    let names: Vec<&str> = images.iter().map(|i| i.0.as_str()).collect();
    let recs = recordings(&names);
    let mut samples: Vec<Sample> = images
        .into_iter()
        .zip(recs)
        .map(|((_, image, pose), (seq, frame))| Sample {
            image,
            pose,
            scene: scene.to_string(),
            seq,
            frame,
        })
        .collect();
    samples.sort_by_key(|s| (s.seq, s.frame));
    samples
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recordings_from_folder_numbers_or_positions() {
        let r = recordings(&["seq1/a.png", "seq1/b.png", "seq3/a.png"]);
        assert_eq!(r, vec![(1, 0), (1, 1), (3, 0)]);
        // Folders without numbers, or with repeated ones: positions by folder name.
        let r = recordings(&["left/x.jpg", "right/x.jpg", "right/y.jpg"]);
        assert_eq!(r, vec![(1, 0), (2, 0), (2, 1)]);
        let r = recordings(&["a1/x.jpg", "b1/x.jpg"]);
        assert_eq!(r, vec![(1, 0), (2, 0)]);
        let r = recordings(&["x.jpg", "y.jpg"]);
        assert_eq!(r, vec![(1, 0), (1, 1)]);
    }
}
