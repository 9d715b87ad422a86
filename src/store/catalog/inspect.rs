//! Read-only queries over the whole catalog, for `vlloc verify` ([`crate::store::verify`]):
//! an open that writes nothing, SQLite's own checks, and every row of the tables that tie
//! generations to segment files. Apart from the reader's and the writer's queries in
//! `catalog.rs` because nothing else needs them; like those, they run in whatever
//! transaction the caller has open ([`Catalog::read_snapshot`]).
use std::path::Path;

use rusqlite::{Connection, OpenFlags};

use super::{
    AXES_COLUMNS, AXES_SINCE, Catalog, CatalogError, PHRASE_VECTORS_SINCE, RADII_COLUMNS,
    SIGHT_SINCE, immutable_uri, le_floats, sqlite, wal_files_exist,
};

/// A row of `generations`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct GenerationRow {
    pub generation: i64,
    pub state: String,
    /// Fingerprint of the model it was built with.
    pub model: Option<String>,
}

/// A row of `segments`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct SegmentRow {
    pub segment: i64,
    pub scan: String,
    /// Relative to the index directory.
    pub file: String,
    /// The generation that wrote it.
    pub generation: i64,
    pub rows: i64,
    pub checksum: i64,
}

/// A row of `segment_views`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct SegmentViewRow {
    pub segment: i64,
    pub ord: i64,
    pub view: String,
    pub row_start: i64,
    pub row_count: i64,
}

/// A row of `generation_scans`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct GenerationScanRow {
    pub generation: i64,
    pub scan: String,
    pub segment: i64,
}

/// A row of `phrase_vectors`, its vector as stored (a trailing partial float dropped).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PhraseVectorRow {
    pub model: String,
    pub phrase: String,
    pub vector: Vec<f32>,
}

/// A row of `PRAGMA foreign_key_check`: `rowid` of `table` refers to a missing `parent` row.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct ForeignKeyViolation {
    pub table: String,
    pub rowid: Option<i64>,
    pub parent: String,
}

impl Catalog {
    /// Opens a catalog to inspect it, writing nothing: no migration, no pragma that changes
    /// the file, and no `-wal`/`-shm` files left behind. A read-only SQLite connection to a
    /// WAL database creates those two files when they are absent and cannot remove them
    /// when it closes; so when they are absent (no connection has the catalog open: the last
    /// one checkpointed and removed them) the file is opened `immutable`, which reads it as
    /// it is, without them and without locks. When they exist (a writer has it open, or a
    /// killed one left its WAL), it is read through them as any reader does.
    pub(crate) fn open_to_verify(path: &Path) -> Result<Catalog, CatalogError> {
        let flags = OpenFlags::SQLITE_OPEN_READ_ONLY
            | OpenFlags::SQLITE_OPEN_URI
            | OpenFlags::SQLITE_OPEN_NO_MUTEX;
        let conn = if wal_files_exist(path) {
            Connection::open_with_flags(path, flags)
        } else {
            Connection::open_with_flags(immutable_uri(path)?, flags)
        }
        .map_err(|e| sqlite(path, e))?;
        conn.busy_timeout(std::time::Duration::from_secs(10))
            .map_err(|e| sqlite(path, e))?;
        Ok(Catalog {
            conn,
            path: path.to_path_buf(),
        })
    }

    /// `PRAGMA integrity_check`: `["ok"]`, or one line per problem SQLite found.
    pub(crate) fn integrity_check(&self) -> Result<Vec<String>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self.conn.prepare("PRAGMA integrity_check").map_err(s)?;
        stmt.query_map([], |r| r.get(0))
            .map_err(s)?
            .collect::<Result<_, _>>()
            .map_err(s)
    }

    /// `PRAGMA foreign_key_check`: every row that refers to a missing row (empty: none).
    pub(crate) fn foreign_key_check(&self) -> Result<Vec<ForeignKeyViolation>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self.conn.prepare("PRAGMA foreign_key_check").map_err(s)?;
        stmt.query_map([], |r| {
            Ok(ForeignKeyViolation {
                table: r.get(0)?,
                rowid: r.get(1)?,
                parent: r.get(2)?,
            })
        })
        .map_err(s)?
        .collect::<Result<_, _>>()
        .map_err(s)
    }

    /// Every generation, oldest first.
    pub(crate) fn all_generations(&self) -> Result<Vec<GenerationRow>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare("SELECT generation, state, model FROM generations ORDER BY generation")
            .map_err(s)?;
        stmt.query_map([], |r| {
            Ok(GenerationRow {
                generation: r.get(0)?,
                state: r.get(1)?,
                model: r.get(2)?,
            })
        })
        .map_err(s)?
        .collect::<Result<_, _>>()
        .map_err(s)
    }

    /// Every segment, by id.
    pub(crate) fn all_segments(&self) -> Result<Vec<SegmentRow>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare(
                "SELECT segment, scan, file, generation, rows, checksum FROM segments ORDER BY segment",
            )
            .map_err(s)?;
        stmt.query_map([], |r| {
            Ok(SegmentRow {
                segment: r.get(0)?,
                scan: r.get(1)?,
                file: r.get(2)?,
                generation: r.get(3)?,
                rows: r.get(4)?,
                checksum: r.get(5)?,
            })
        })
        .map_err(s)?
        .collect::<Result<_, _>>()
        .map_err(s)
    }

    /// Every segment's views, by segment and order.
    pub(crate) fn all_segment_views(&self) -> Result<Vec<SegmentViewRow>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare(
                "SELECT segment, ord, view, row_start, row_count FROM segment_views ORDER BY segment, ord",
            )
            .map_err(s)?;
        stmt.query_map([], |r| {
            Ok(SegmentViewRow {
                segment: r.get(0)?,
                ord: r.get(1)?,
                view: r.get(2)?,
                row_start: r.get(3)?,
                row_count: r.get(4)?,
            })
        })
        .map_err(s)?
        .collect::<Result<_, _>>()
        .map_err(s)
    }

    /// The objects (scan, ord) whose box radii or axes are only partly stored: some of the
    /// columns NULL, others not, which vlloc's writer never leaves and its reader takes as
    /// no box (radii) or a building-aligned one (axes).
    pub(crate) fn half_stored_boxes(&self) -> Result<Vec<(String, i64)>, CatalogError> {
        let version = self.user_version()?;
        let mut groups = Vec::new();
        if version >= SIGHT_SINCE {
            groups.push(RADII_COLUMNS.as_slice());
        }
        if version >= AXES_SINCE {
            groups.push(AXES_COLUMNS.as_slice());
        }
        if groups.is_empty() {
            return Ok(Vec::new());
        }
        // A group is half stored when its count of NULLs is neither none nor all.
        let half = groups
            .iter()
            .map(|g| {
                let nulls: Vec<String> = g.iter().map(|c| format!("({c} IS NULL)")).collect();
                format!("({}) NOT IN (0, {})", nulls.join(" + "), g.len())
            })
            .collect::<Vec<_>>()
            .join(" OR ");
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare(&format!(
                "SELECT scan, ord FROM objects WHERE {half} ORDER BY scan, ord"
            ))
            .map_err(s)?;
        stmt.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
            .map_err(s)?
            .collect::<Result<_, _>>()
            .map_err(s)
    }

    /// Every phrase vector, by model and phrase; none in a catalog older than the table.
    pub(crate) fn all_phrase_vectors(&self) -> Result<Vec<PhraseVectorRow>, CatalogError> {
        if self.user_version()? < PHRASE_VECTORS_SINCE {
            return Ok(Vec::new());
        }
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare("SELECT model, phrase, vector FROM phrase_vectors ORDER BY model, phrase")
            .map_err(s)?;
        stmt.query_map([], |r| {
            Ok(PhraseVectorRow {
                model: r.get(0)?,
                phrase: r.get(1)?,
                vector: le_floats(&r.get::<_, Vec<u8>>(2)?),
            })
        })
        .map_err(s)?
        .collect::<Result<_, _>>()
        .map_err(s)
    }

    /// Every scan-to-segment mapping of every generation, by generation and scan.
    pub(crate) fn all_generation_scans(&self) -> Result<Vec<GenerationScanRow>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare(
                "SELECT generation, scan, segment FROM generation_scans ORDER BY generation, scan",
            )
            .map_err(s)?;
        stmt.query_map([], |r| {
            Ok(GenerationScanRow {
                generation: r.get(0)?,
                scan: r.get(1)?,
                segment: r.get(2)?,
            })
        })
        .map_err(s)?
        .collect::<Result<_, _>>()
        .map_err(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inspecting_a_closed_catalog_leaves_no_file_behind() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a catalog%.sqlite");
        drop(Catalog::open(&path).unwrap());
        let before = std::fs::read(&path).unwrap();
        let c = Catalog::open_to_verify(&path).unwrap();
        assert_eq!(c.integrity_check().unwrap(), vec!["ok".to_string()]);
        assert!(c.foreign_key_check().unwrap().is_empty());
        assert!(c.all_generations().unwrap().is_empty());
        drop(c);
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
        assert_eq!(std::fs::read(&path).unwrap(), before);
    }
}
