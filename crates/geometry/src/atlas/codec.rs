//! The atlas cache: the built atlas as bytes headed by a fingerprint of what it was built from,
//! so that a cache for other data or another config is rebuilt rather than read.

use std::path::Path;

use super::*;

/// First bytes of an atlas cache file (format version 1).
const CACHE_MAGIC: &[u8; 8] = b"MSFMATL1";

impl AffineProxyAtlas {
    /// FNV-1a over the inputs of [`AffineProxyAtlas::build`]: a cache written for other data or
    /// another config has another fingerprint.
    pub fn fingerprint(
        anchors: &[f64],
        dim: usize,
        conditions: &[f64],
        config: &AtlasConfig,
    ) -> u64 {
        let (rank_kind, rank_value) = match config.rank {
            RankRule::Fixed(d) => (1u64, d as f64),
            RankRule::Energy(e) => (2u64, e),
        };
        let header = [
            dim as u64,
            config.neighbours as u64,
            rank_kind,
            rank_value.to_bits(),
            config.action_weight.to_bits(),
        ];
        let words = header.into_iter().chain(anchors.iter().chain(conditions).map(|v| v.to_bits()));
        words.fold(0xcbf2_9ce4_8422_2325u64, |hash, word| {
            word.to_le_bytes()
                .iter()
                .fold(hash, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
        })
    }

    /// The atlas (anchors, conditions, ranks, bases) as bytes, headed by `fingerprint`.
    pub fn to_bytes(&self, fingerprint: u64) -> Vec<u8> {
        let mut bytes = Vec::with_capacity(
            8 * (8 + self.anchors.len() + self.conditions.len() + self.bases.len()),
        );
        bytes.extend_from_slice(CACHE_MAGIC);
        let header = [
            fingerprint,
            self.dim as u64,
            self.cond_dim as u64,
            self.action_weight.to_bits(),
            self.len() as u64,
        ];
        for word in header.into_iter().chain(self.ranks.iter().map(|&r| r as u64)) {
            bytes.extend_from_slice(&word.to_le_bytes());
        }
        for v in self.anchors.iter().chain(&self.conditions).chain(&self.bases) {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        bytes
    }

    /// Writes the atlas to `path` through a temporary file.
    pub fn save(&self, path: &Path, fingerprint: u64) -> Result<(), GeometryError> {
        let cache_error = |e: std::io::Error| GeometryError::Cache {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, self.to_bytes(fingerprint)).map_err(cache_error)?;
        std::fs::rename(&tmp, path).map_err(cache_error)
    }

    /// Reads an atlas written by [`AffineProxyAtlas::save`]; `None` when the file is absent or was
    /// written for another fingerprint (the caller rebuilds).
    pub fn load(path: &Path, fingerprint: u64) -> Result<Option<Self>, GeometryError> {
        let Ok(bytes) = std::fs::read(path) else { return Ok(None) };
        let (atlas, written_for) = Self::from_bytes(&bytes, path)?;
        Ok((written_for == fingerprint).then_some(atlas))
    }

    /// Parses [`AffineProxyAtlas::to_bytes`]; returns the atlas and the fingerprint it was written
    /// with. `path` names the source in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<(Self, u64), GeometryError> {
        let corrupt = |what: &str| GeometryError::Cache {
            path: path.to_path_buf(),
            message: format!("corrupt: {what}"),
        };
        let body = bytes.strip_prefix(CACHE_MAGIC.as_slice()).ok_or_else(|| corrupt("magic"))?;
        if body.len() % 8 != 0 {
            return Err(corrupt("length"));
        }
        let mut words =
            body.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")));
        let mut next = || words.next().ok_or_else(|| corrupt("truncated"));
        let fingerprint = next()?;
        let (dim, cond_dim) = (next()? as usize, next()? as usize);
        let action_weight = f64::from_bits(next()?);
        let count = next()? as usize;
        let ranks =
            (0..count).map(|_| next().map(|r| r as usize)).collect::<Result<Vec<_>, _>>()?;
        if ranks.iter().any(|&r| r > dim) {
            return Err(corrupt("rank above the dimension"));
        }
        let mut floats = |len: usize| {
            (0..len).map(|_| next().map(f64::from_bits)).collect::<Result<Vec<_>, _>>()
        };
        let size = |a: usize, b: usize| a.checked_mul(b).ok_or_else(|| corrupt("sizes"));
        let anchors = floats(size(count, dim)?)?;
        let conditions = floats(size(count, cond_dim)?)?;
        let bases = floats(size(ranks.iter().sum::<usize>(), dim)?)?;
        if next().is_ok() {
            return Err(corrupt("trailing bytes"));
        }
        let mut atlas = Self {
            dim,
            cond_dim,
            action_weight,
            anchors,
            conditions,
            ranks,
            bases,
            basis_offsets: Vec::new(),
            action_tree: KeyTree::default(),
            joint_tree: KeyTree::default(),
        };
        atlas.build_trees();
        atlas.finish();
        Ok((atlas, fingerprint))
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{config, planar_points};
    use super::*;

    #[test]
    fn the_cache_round_trips_and_refuses_other_fingerprints() {
        let (points, _, _) = planar_points(120, 4);
        let conditions: Vec<f64> = points.chunks(5).map(|p| p[0] * 0.5).collect();
        let config = config(RankRule::Energy(0.9));
        let atlas =
            AffineProxyAtlas::build(points.clone(), 5, Some((conditions.clone(), 1)), &config)
                .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("atlas.bin");
        let print = AffineProxyAtlas::fingerprint(&points, 5, &conditions, &config);
        atlas.save(&path, print).unwrap();
        let loaded = AffineProxyAtlas::load(&path, print).unwrap().unwrap();
        assert_eq!(loaded.ranks, atlas.ranks);
        assert_eq!((&loaded.bases, &loaded.basis_offsets), (&atlas.bases, &atlas.basis_offsets));
        let query: Vec<f64> = points[..50].iter().map(|v| v + 0.01).collect();
        let query_conditions = &conditions[..10];
        let (keys, width) = atlas.selection_keys(Selector::Joint).unwrap();
        let queries = atlas.query_keys(&query, query_conditions, Selector::Joint);
        let nearest: Vec<usize> = queries
            .chunks(width)
            .map(|q| {
                let d = |k: &[f64]| k.iter().zip(q).map(|(a, b)| (a - b).powi(2)).sum::<f64>();
                (0..keys.len() / width)
                    .min_by(|&a, &b| {
                        d(&keys[a * width..][..width]).total_cmp(&d(&keys[b * width..][..width]))
                    })
                    .unwrap()
            })
            .collect();
        assert_eq!(nearest, atlas.select(&query, Some(query_conditions), Selector::Joint).unwrap());
        assert_eq!(
            loaded.select(&query, Some(query_conditions), Selector::Joint).unwrap(),
            atlas.select(&query, Some(query_conditions), Selector::Joint).unwrap()
        );
        let other = AffineProxyAtlas::fingerprint(
            &points,
            5,
            &conditions,
            &AtlasConfig { neighbours: 9, ..config },
        );
        assert_ne!(other, print);
        assert!(AffineProxyAtlas::load(&path, other).unwrap().is_none());
        assert!(AffineProxyAtlas::load(&dir.path().join("absent.bin"), print).unwrap().is_none());
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 12]).unwrap();
        assert!(
            AffineProxyAtlas::load(&path, print).unwrap_err().to_string().contains("atlas.bin")
        );
        let longer = [bytes.as_slice(), &[0; 8]].concat();
        assert!(
            AffineProxyAtlas::from_bytes(&longer, &path)
                .unwrap_err()
                .to_string()
                .contains("trailing")
        );
        assert_eq!(AffineProxyAtlas::from_bytes(&bytes, &path).unwrap().1, print);
    }
}
