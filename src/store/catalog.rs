//! The SQLite catalog: scans, views, regions, edges, distance matrices, models, generations.
//!
//! The schema lives in `schema.sql` at the repository root, compiled into the binary and
//! applied as numbered migrations (`PRAGMA user_version`), in WAL mode so readers are never
//! blocked by a writer. Readers open the file read-only ([`Catalog::open_read_only`]) and never
//! migrate or write it, so an index on read-only storage can be queried. Ingesting a scan is idempotent: its content hash is stored, the same
//! content is a no-op, and changed content replaces the scan's rows in one transaction.
//!
//! Every SQL statement of the store is in this file: [`super::index_dir`] keeps its
//! generations, segments and configuration through the methods of the second `impl Catalog`
//! block, which name what they do and say which transaction they run in.
use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::ops::Range;
use std::path::{Path, PathBuf};

use rusqlite::{Connection, OptionalExtension, params};
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::dataset::{Edge, REGION_LABELS, Scan, ScanObject, View, house};
use crate::graph::{DistMatrix, components};

const SCHEMA: &str = include_str!("../../schema.sql");

pub(crate) mod inspect;

/// The model an index is built with.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelInfo {
    /// Human-readable name (the model's `source`, or its directory name).
    pub name: String,
    /// Hex sha256 fingerprint of the model files.
    pub fingerprint: String,
    /// Embedding dimension.
    pub dim: usize,
    /// Softmax multiplier (exp of CLIP's trained logit scale).
    pub logit_scale: f32,
}

/// A view that has no vector in a generation.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Failure {
    /// Scan id.
    pub scan: String,
    /// View id.
    pub view: String,
    /// The image file concerned, if any.
    pub path: Option<String>,
    /// What went wrong.
    pub reason: String,
}

/// A catalog operation failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CatalogError {
    /// SQLite reported an error.
    #[error("{}: {source}", path.display())]
    Sqlite {
        /// The catalog file.
        path: PathBuf,
        /// What SQLite said.
        source: rusqlite::Error,
    },
    /// The catalog file could not be looked at.
    #[error("{}: {source}", path.display())]
    Io {
        /// The catalog file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The file was written by a newer vlloc.
    #[error("{}: catalog schema version {found} is newer than this vlloc supports ({supported}); upgrade vlloc", path.display())]
    TooNew {
        /// The catalog file.
        path: PathBuf,
        /// Version in the file.
        found: i64,
        /// Newest version this binary knows.
        supported: i64,
    },
    /// Stored data does not have the shape the schema promises.
    #[error("{}: corrupt catalog: {reason}", path.display())]
    Corrupt {
        /// The catalog file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// What ingesting a scan did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ingested {
    /// The scan was new.
    Inserted,
    /// The scan was there with other content and was replaced.
    Replaced,
    /// The same content was already stored.
    Unchanged,
}

/// An open catalog.
pub struct Catalog {
    conn: Connection,
    path: PathBuf,
}

/// The migrations in `schema.sql`, as (number, SQL): each starts at a line that is exactly
/// `-- migration N` and runs to the next one.
fn migrations() -> Vec<(i64, String)> {
    let mut out: Vec<(i64, String)> = Vec::new();
    for line in SCHEMA.lines() {
        if let Some(number) = line
            .strip_prefix("-- migration ")
            .and_then(|n| n.trim().parse().ok())
        {
            out.push((number, String::new()));
        } else if let Some((_, sql)) = out.last_mut() {
            sql.push_str(line);
            sql.push('\n');
        }
    }
    out
}

/// Schema version this binary writes.
pub fn schema_version() -> i64 {
    migrations().last().map_or(0, |m| m.0)
}

/// The oldest schema a reader reads as it is. The migrations after it only add data a
/// reader does without (migration 4's phrase vectors: suggestions then encode their phrases;
/// migration 5's object sizes and lines of sight: the visibility curves then weigh only
/// whether a thing is in the view's room, how near, and how large a default box looks;
/// migration 6's box axes: every box is then taken as aligned with the building's axes), so
/// an index built by an earlier release stays readable on read-only storage; an older one
/// needs a writer to upgrade it.
pub(crate) const OLDEST_READABLE: i64 = 3;

/// The first schema with the `phrase_vectors` table.
pub(crate) const PHRASE_VECTORS_SINCE: i64 = 4;

/// The first schema with objects' sizes and the `sight` table.
pub(crate) const SIGHT_SINCE: i64 = 5;

/// The first schema with objects' box axes.
pub(crate) const AXES_SINCE: i64 = 6;

/// The `objects` columns of a box's radii (migration 5) and of its first two axes
/// (migration 6), in the order they are read.
pub(crate) const RADII_COLUMNS: [&str; 3] = ["rx", "ry", "rz"];
pub(crate) const AXES_COLUMNS: [&str; 6] = ["a0x", "a0y", "a0z", "a1x", "a1y", "a1z"];

impl Catalog {
    /// Opens (creating if needed) a catalog file and brings its schema up to date.
    pub fn open(path: &Path) -> Result<Catalog, CatalogError> {
        let conn = Connection::open(path).map_err(|e| sqlite(path, e))?;
        Catalog::setup(conn, path)
    }

    /// Opens an existing catalog for reading only: no migration, no `journal_mode` change,
    /// nothing written to it, so it works on read-only storage and leaves the file's bytes
    /// alone. In a writable directory SQLite creates the WAL's companions (`-wal`, `-shm`:
    /// its shared-memory index, through which a reader sees a writer's commits) if no
    /// connection has; a reader that must leave even those alone is `vlloc verify`'s
    /// [`Catalog::open_to_verify`], which cannot follow later commits.
    /// An empty file, a file of a schema older than [`OLDEST_READABLE`] (which only a
    /// writer upgrades) and a newer one are refused with what to do.
    pub fn open_read_only(path: &Path) -> Result<Catalog, CatalogError> {
        use rusqlite::OpenFlags;
        let flags = OpenFlags::SQLITE_OPEN_READ_ONLY
            | OpenFlags::SQLITE_OPEN_NO_MUTEX
            | OpenFlags::SQLITE_OPEN_URI;
        let s = |e| sqlite(path, e);
        let io = |source| CatalogError::Io {
            path: path.to_path_buf(),
            source,
        };
        let len = std::fs::metadata(path).map_err(io)?.len();
        if len == 0 {
            return Err(CatalogError::Corrupt {
                path: path.to_path_buf(),
                reason: "the file is empty (0 bytes); rebuild the index with `vlloc index`".into(),
            });
        }
        let conn = Connection::open_with_flags(path, flags).map_err(s)?;
        let conn = match conn.pragma_query_value(None, "user_version", |r| r.get::<_, i64>(0)) {
            Ok(_) => conn,
            // A WAL database needs its `-shm` file to be read. Where no connection has it open
            // (no `-wal`/`-shm` beside it) and it cannot be created (read-only directory),
            // SQLite refuses even a reader; with no writer to coordinate with, reading it as
            // immutable is what its documentation prescribes for read-only media.
            Err(e) if is_read_only_refusal(&e) && !wal_files_exist(path) => {
                drop(conn);
                Connection::open_with_flags(immutable_uri(path)?, flags).map_err(s)?
            }
            Err(e) => return Err(s(e)),
        };
        conn.busy_timeout(std::time::Duration::from_secs(30))
            .map_err(s)?;
        let catalog = Catalog {
            conn,
            path: path.to_path_buf(),
        };
        let found = catalog.user_version()?;
        let supported = schema_version();
        if found > supported {
            return Err(CatalogError::TooNew {
                path: path.to_path_buf(),
                found,
                supported,
            });
        }
        if found < OLDEST_READABLE {
            return Err(CatalogError::Corrupt {
                path: path.to_path_buf(),
                reason: if found == 0 {
                    "not a vlloc catalog (it has no vlloc schema)".into()
                } else {
                    format!(
                        "catalog schema version {found} is older than this vlloc's ({supported}); \
                         readers do not write, so run `vlloc index` on it once to upgrade it"
                    )
                },
            });
        }
        Ok(catalog)
    }

    /// An in-memory catalog, for tests and one-off computations.
    pub fn open_in_memory() -> Result<Catalog, CatalogError> {
        let conn = Connection::open_in_memory().map_err(|e| sqlite(Path::new(":memory:"), e))?;
        Catalog::setup(conn, Path::new(":memory:"))
    }

    fn setup(conn: Connection, path: &Path) -> Result<Catalog, CatalogError> {
        let mut catalog = Catalog {
            conn,
            path: path.to_path_buf(),
        };
        let s = |e| sqlite(path, e);
        catalog
            .conn
            .busy_timeout(std::time::Duration::from_secs(30))
            .map_err(s)?;
        catalog
            .conn
            .pragma_update(None, "journal_mode", "WAL")
            .map_err(s)?;
        // Said, not left to the build's default: a commit is on disk when it returns.
        catalog
            .conn
            .pragma_update(None, "synchronous", "FULL")
            .map_err(s)?;
        catalog
            .conn
            .pragma_update(None, "foreign_keys", "ON")
            .map_err(s)?;
        catalog.migrate()?;
        Ok(catalog)
    }

    fn migrate(&mut self) -> Result<(), CatalogError> {
        let path = self.path.clone();
        let s = |e| sqlite(&path, e);
        let current: i64 = self
            .conn
            .pragma_query_value(None, "user_version", |r| r.get(0))
            .map_err(s)?;
        let supported = schema_version();
        if current > supported {
            return Err(CatalogError::TooNew {
                path,
                found: current,
                supported,
            });
        }
        for (number, sql) in migrations().into_iter().filter(|m| m.0 > current) {
            let tx = self.conn.transaction().map_err(s)?;
            tx.execute_batch(&sql).map_err(s)?;
            if number == 1 {
                for (code, name) in REGION_LABELS {
                    tx.execute(
                        "INSERT INTO region_labels (code, name) VALUES (?1, ?2)",
                        params![code.to_string(), name],
                    )
                    .map_err(s)?;
                }
            }
            tx.pragma_update(None, "user_version", number).map_err(s)?;
            tx.commit().map_err(s)?;
        }
        Ok(())
    }

    /// The schema version stored in the file.
    pub fn user_version(&self) -> Result<i64, CatalogError> {
        self.conn
            .pragma_query_value(None, "user_version", |r| r.get(0))
            .map_err(|e| sqlite(&self.path, e))
    }

    /// The underlying connection, for modules that own other tables (index, generations).
    pub fn connection(&self) -> &Connection {
        &self.conn
    }

    /// The underlying connection, mutably (transactions).
    pub fn connection_mut(&mut self) -> &mut Connection {
        &mut self.conn
    }

    /// The catalog file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Runs `f` inside one read transaction: under WAL, everything it reads comes from the
    /// same committed state, however many writers commit meanwhile.
    pub fn read_snapshot<T, E: From<CatalogError>>(
        &self,
        f: impl FnOnce(&Catalog) -> Result<T, E>,
    ) -> Result<T, E> {
        self.conn
            .execute_batch("BEGIN DEFERRED")
            .map_err(|e| sqlite(&self.path, e))?;
        let out = f(self);
        // A read transaction has nothing to roll back; ending it releases the snapshot.
        self.conn
            .execute_batch("COMMIT")
            .map_err(|e| sqlite(&self.path, e))?;
        out
    }

    /// Stores a scan with its distance matrix. Idempotent (see the module docs). Runs in a
    /// savepoint, so it joins an enclosing transaction (a generation commit) when there is one.
    pub fn ingest_scan(
        &mut self,
        scan: &Scan,
        distances: &DistMatrix,
    ) -> Result<Ingested, CatalogError> {
        let path = self.path.clone();
        let s = |e| sqlite(&path, e);
        let hash = content_hash(scan);
        let tx = self.conn.savepoint().map_err(s)?;
        let stored: Option<String> = tx
            .query_row(
                "SELECT content_hash FROM scans WHERE scan = ?1",
                [&scan.id],
                |r| r.get(0),
            )
            .optional()
            .map_err(s)?;
        let outcome = match stored {
            Some(h) if h == hash => return Ok(Ingested::Unchanged),
            Some(_) => {
                tx.execute("DELETE FROM scans WHERE scan = ?1", [&scan.id])
                    .map_err(s)?;
                Ingested::Replaced
            }
            None => Ingested::Inserted,
        };
        insert_scan(&tx, scan, distances, &hash).map_err(s)?;
        tx.commit().map_err(s)?;
        Ok(outcome)
    }

    /// Scan ids in the catalog, sorted.
    pub fn scan_ids(&self) -> Result<Vec<String>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare("SELECT scan FROM scans ORDER BY scan")
            .map_err(s)?;
        let ids = stmt.query_map([], |r| r.get(0)).map_err(s)?;
        ids.collect::<Result<_, _>>().map_err(s)
    }

    /// Reads a scan back (views in catalog order, edges, levels, regions).
    pub fn load_scan(&self, id: &str) -> Result<Option<Scan>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let head: Option<(i64, Option<String>)> = self
            .conn
            .query_row(
                "SELECT records, region_source FROM scans WHERE scan = ?1",
                [id],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .optional()
            .map_err(s)?;
        let Some((records, region_source)) = head else {
            return Ok(None);
        };
        let mut stmt = self
            .conn
            .prepare("SELECT level_index, label FROM levels WHERE scan = ?1 ORDER BY rowid")
            .map_err(s)?;
        let levels = stmt
            .query_map([id], |r| {
                Ok(house::Level {
                    index: r.get(0)?,
                    label: r.get(1)?,
                })
            })
            .map_err(s)?
            .collect::<Result<Vec<_>, _>>()
            .map_err(s)?;
        let mut stmt = self
            .conn
            .prepare(
                "SELECT region_index, level_index, code, x, y, z, xlo, ylo, zlo, xhi, yhi, zhi
                 FROM regions WHERE scan = ?1 ORDER BY rowid",
            )
            .map_err(s)?;
        let regions = stmt
            .query_map([id], |r| {
                let code: String = r.get(2)?;
                Ok(house::Region {
                    index: r.get(0)?,
                    level: r.get(1)?,
                    code: code.chars().next().unwrap_or('-'),
                    position: [r.get(3)?, r.get(4)?, r.get(5)?],
                    bbox: [
                        r.get(6)?,
                        r.get(7)?,
                        r.get(8)?,
                        r.get(9)?,
                        r.get(10)?,
                        r.get(11)?,
                    ],
                })
            })
            .map_err(s)?
            .collect::<Result<Vec<_>, _>>()
            .map_err(s)?;
        let version = self.user_version()?;
        let with_sight = version >= SIGHT_SINCE;
        // A schema from before a group of columns reads NULL in their place.
        let columns = |names: &[&str], since: i64| {
            let read = |name| if version >= since { name } else { "NULL" };
            names
                .iter()
                .copied()
                .map(read)
                .collect::<Vec<_>>()
                .join(", ")
        };
        let mut stmt = self
            .conn
            .prepare(&format!(
                "SELECT region_index, name, mpcat40, x, y, z, {}, {} FROM objects
                 WHERE scan = ?1 ORDER BY ord",
                columns(&RADII_COLUMNS, SIGHT_SINCE),
                columns(&AXES_COLUMNS, AXES_SINCE)
            ))
            .map_err(s)?;
        let objects = stmt
            .query_map([id], |r| {
                let region_index: Option<i64> = r.get(0)?;
                let radii: [Option<f64>; 3] = [r.get(6)?, r.get(7)?, r.get(8)?];
                let axes: [Option<f64>; 6] = [
                    r.get(9)?,
                    r.get(10)?,
                    r.get(11)?,
                    r.get(12)?,
                    r.get(13)?,
                    r.get(14)?,
                ];
                Ok(ScanObject {
                    region: region_index.and_then(|ri| regions.iter().position(|g| g.index == ri)),
                    name: r.get(1)?,
                    mpcat40: r.get(2)?,
                    position: [r.get(3)?, r.get(4)?, r.get(5)?],
                    half_extents: match radii {
                        [Some(x), Some(y), Some(z)] => Some([x, y, z]),
                        _ => None,
                    },
                    axes: match axes {
                        [Some(a), Some(b), Some(c), Some(d), Some(e), Some(f)] => {
                            Some([[a, b, c], [d, e, f]])
                        }
                        _ => None,
                    },
                })
            })
            .map_err(s)?
            .collect::<Result<Vec<_>, _>>()
            .map_err(s)?;
        let mut stmt = self
            .conn
            .prepare("SELECT view, record, x, y, z, height, region_index FROM views WHERE scan = ?1 ORDER BY ord")
            .map_err(s)?;
        let views = stmt
            .query_map([id], |r| {
                let region_index: Option<i64> = r.get(6)?;
                Ok(View {
                    id: r.get(0)?,
                    record: r.get::<_, i64>(1)? as usize,
                    position: [r.get(2)?, r.get(3)?, r.get(4)?],
                    height: r.get(5)?,
                    region: region_index.and_then(|ri| regions.iter().position(|g| g.index == ri)),
                })
            })
            .map_err(s)?
            .collect::<Result<Vec<_>, _>>()
            .map_err(s)?;
        let mut stmt = self
            .conn
            .prepare("SELECT a, b, length FROM edges WHERE scan = ?1 ORDER BY a, b")
            .map_err(s)?;
        let edges = stmt
            .query_map([id], |r| {
                Ok(Edge {
                    a: r.get::<_, i64>(0)? as usize,
                    b: r.get::<_, i64>(1)? as usize,
                    length: r.get(2)?,
                })
            })
            .map_err(s)?
            .collect::<Result<Vec<_>, _>>()
            .map_err(s)?;
        let sight = if with_sight {
            let mut stmt = self
                .conn
                .prepare("SELECT a, b FROM sight WHERE scan = ?1 ORDER BY a, b")
                .map_err(s)?;
            // The table's CHECKs keep ords non-negative; a damaged file is an error, not a
            // wrapped index.
            let ord = |r: &rusqlite::Row, i: usize| -> rusqlite::Result<usize> {
                let x: i64 = r.get(i)?;
                usize::try_from(x).map_err(|_| rusqlite::Error::IntegralValueOutOfRange(i, x))
            };
            stmt.query_map([id], |r| Ok((ord(r, 0)?, ord(r, 1)?)))
                .map_err(s)?
                .collect::<Result<Vec<_>, _>>()
                .map_err(s)?
        } else {
            Vec::new()
        };
        Ok(Some(Scan {
            id: id.to_string(),
            records: records as usize,
            views,
            edges,
            levels,
            regions,
            objects,
            sight,
            region_source: region_source.map(PathBuf::from),
        }))
    }

    /// A scan's distance matrix.
    pub fn distances(&self, id: &str) -> Result<Option<DistMatrix>, CatalogError> {
        let row: Option<(i64, Vec<u8>)> = self
            .conn
            .query_row(
                "SELECT n, matrix FROM distances WHERE scan = ?1",
                [id],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .optional()
            .map_err(|e| sqlite(&self.path, e))?;
        let Some((n, bytes)) = row else {
            return Ok(None);
        };
        // A damaged row's n may be negative or too large to square: no matrix has its bytes.
        let n = usize::try_from(n).unwrap_or(usize::MAX);
        DistMatrix::from_raw(n, le_floats(&bytes))
            .map(Some)
            .ok_or_else(|| CatalogError::Corrupt {
                path: self.path.clone(),
                reason: format!(
                    "distance matrix of scan {id} has {} bytes, not the {}^2 x 4 of its views",
                    bytes.len(),
                    n
                ),
            })
    }
}

/// One view's place in a segment, in the segment's view order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SegmentView {
    /// View id.
    pub view: String,
    /// sha256 of the view's image files (None without an image).
    pub content_hash: Option<String>,
    /// Rows the view has in the segment (0: it failed).
    pub row_count: usize,
}

/// A scan of a generation with the segment file that holds its rows.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GenerationScan {
    /// Scan id.
    pub scan: String,
    /// The segment's id.
    pub segment: i64,
    /// The segment file, relative to the index directory.
    pub file: String,
    /// CRC-32 of the segment's body, as recorded when it was written.
    pub checksum: u32,
}

/// The new generation [`Catalog::begin_generation`] started.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NewGeneration {
    /// Its number.
    pub generation: i64,
    /// The live (last committed) generation when it started, if any.
    pub previous: Option<i64>,
}

/// The tables of an index directory's generations (`generations`, `models`, `segments`,
/// `segment_views`, `generation_scans`, `failures`, `index_config`): every statement
/// [`super::index_dir`] runs. Methods that run their own transaction say so; the others run
/// in whatever transaction the caller has open ([`Catalog::begin_write`],
/// [`Catalog::read_snapshot`]) or on their own.
impl Catalog {
    /// Starts a generation in one transaction: generations left `building` by a killed
    /// run are marked `aborted` (the caller holds the writer lock), the model is recorded
    /// if new, and a `building` generation is inserted.
    pub fn begin_generation(&mut self, model: &ModelInfo) -> Result<NewGeneration, CatalogError> {
        let path = self.path.clone();
        let s = |e| sqlite(&path, e);
        let tx = self.conn.transaction().map_err(s)?;
        tx.execute(
            "UPDATE generations SET state = 'aborted' WHERE state = 'building'",
            [],
        )
        .map_err(s)?;
        tx.execute(
            "INSERT OR IGNORE INTO models (fingerprint, name, dim, logit_scale) VALUES (?1, ?2, ?3, ?4)",
            params![model.fingerprint, model.name, model.dim as i64, model.logit_scale as f64],
        )
        .map_err(s)?;
        let previous = live_generation(&tx).map_err(s)?;
        tx.execute(
            "INSERT INTO generations (state, model) VALUES ('building', ?1)",
            [&model.fingerprint],
        )
        .map_err(s)?;
        let generation = tx.last_insert_rowid();
        tx.commit().map_err(s)?;
        Ok(NewGeneration {
            generation,
            previous,
        })
    }

    /// The number of the live (last committed) generation, if any.
    pub fn live_generation(&self) -> Result<Option<i64>, CatalogError> {
        live_generation(&self.conn).map_err(|e| sqlite(&self.path, e))
    }

    /// The content hashes with `row_count` rows in segments of `scan`.
    pub fn stored_hashes(
        &self,
        scan: &str,
        row_count: usize,
    ) -> Result<HashSet<String>, CatalogError> {
        let sqlite = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare(
                "SELECT DISTINCT v.content_hash FROM segment_views v JOIN segments s USING (segment)
                 WHERE s.scan = ?1 AND v.content_hash IS NOT NULL AND v.row_count = ?2",
            )
            .map_err(sqlite)?;
        let rows = stmt
            .query_map(params![scan, row_count as i64], |r| r.get(0))
            .map_err(sqlite)?;
        rows.collect::<Result<HashSet<String>, _>>().map_err(sqlite)
    }

    /// The newest segment rows of a view with this content hash and this many rows: the
    /// segment file, the rows in it, and the checksum recorded for the file. Rows a damaged
    /// catalog gives negative or past the end of numbers are none.
    pub fn stored_rows(
        &self,
        content_hash: &str,
        row_count: usize,
    ) -> Result<Option<(String, Range<usize>, u32)>, CatalogError> {
        let hit: Option<(String, i64, i64, i64)> = self
            .conn
            .query_row(
                "SELECT s.file, v.row_start, v.row_count, s.checksum FROM segment_views v JOIN segments s USING (segment)
                 WHERE v.content_hash = ?1 AND v.row_count = ?2 ORDER BY s.segment DESC LIMIT 1",
                params![content_hash, row_count as i64],
                |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)),
            )
            .optional()
            .map_err(|e| sqlite(&self.path, e))?;
        Ok(hit.and_then(|(file, start, count, checksum)| {
            Some((
                file,
                row_range(start, count)?,
                u32::try_from(checksum).ok()?,
            ))
        }))
    }

    /// Records a durable segment file of `scan` written by `generation` and its views (in
    /// order, their rows consecutive from row 0), in one transaction. Returns its id.
    pub fn record_segment(
        &mut self,
        scan: &str,
        file: &str,
        generation: i64,
        rows: usize,
        checksum: u32,
        views: &[SegmentView],
    ) -> Result<i64, CatalogError> {
        let path = self.path.clone();
        let s = |e| sqlite(&path, e);
        let tx = self.conn.transaction().map_err(s)?;
        tx.execute(
            "INSERT INTO segments (scan, file, generation, rows, checksum) VALUES (?1, ?2, ?3, ?4, ?5)",
            params![scan, file, generation, rows as i64, checksum as i64],
        )
        .map_err(s)?;
        let segment = tx.last_insert_rowid();
        let mut row = 0usize;
        for (ord, v) in views.iter().enumerate() {
            tx.execute(
                "INSERT INTO segment_views (segment, ord, view, content_hash, row_start, row_count)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                params![
                    segment,
                    ord as i64,
                    v.view,
                    v.content_hash,
                    row as i64,
                    v.row_count as i64
                ],
            )
            .map_err(s)?;
            row += v.row_count;
        }
        tx.commit().map_err(s)?;
        Ok(segment)
    }

    /// The segment `generation` maps `scan` to, if it has the scan.
    pub fn generation_segment(
        &self,
        generation: i64,
        scan: &str,
    ) -> Result<Option<i64>, CatalogError> {
        self.conn
            .query_row(
                "SELECT segment FROM generation_scans WHERE generation = ?1 AND scan = ?2",
                params![generation, scan],
                |r| r.get(0),
            )
            .optional()
            .map_err(|e| sqlite(&self.path, e))
    }

    /// A segment's views, in order.
    pub fn segment_views(&self, segment: i64) -> Result<Vec<SegmentView>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare("SELECT view, content_hash, row_count FROM segment_views WHERE segment = ?1 ORDER BY ord")
            .map_err(s)?;
        stmt.query_map([segment], |r| {
            Ok(SegmentView {
                view: r.get(0)?,
                content_hash: r.get(1)?,
                row_count: r.get::<_, i64>(2)? as usize,
            })
        })
        .map_err(s)?
        .collect::<Result<_, _>>()
        .map_err(s)
    }

    /// A segment's views with their rows, in order.
    pub fn segment_rows(&self, segment: i64) -> Result<Vec<(String, Range<usize>)>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare("SELECT view, row_start, row_count FROM segment_views WHERE segment = ?1 ORDER BY ord")
            .map_err(s)?;
        let rows: Vec<(String, i64, i64)> = stmt
            .query_map([segment], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))
            .map_err(s)?
            .collect::<Result<_, _>>()
            .map_err(s)?;
        rows.into_iter()
            .map(|(view, start, count)| {
                row_range(start, count)
                    .map(|r| (view.clone(), r))
                    .ok_or_else(|| CatalogError::Corrupt {
                        path: self.path.clone(),
                        reason: format!(
                            "segment {segment}: view {view} has rows {start} + {count}, not a range"
                        ),
                    })
            })
            .collect()
    }

    /// Starts a write transaction that takes SQLite's write lock at once (`BEGIN
    /// IMMEDIATE`); end it with [`Catalog::end_write`].
    pub fn begin_write(&self) -> Result<(), CatalogError> {
        self.conn
            .execute_batch("BEGIN IMMEDIATE")
            .map_err(|e| sqlite(&self.path, e))
    }

    /// Ends the transaction [`Catalog::begin_write`] started: commits it if `commit`, else
    /// rolls it back.
    pub fn end_write(&self, commit: bool) -> Result<(), CatalogError> {
        let end = if commit { "COMMIT" } else { "ROLLBACK" };
        self.conn
            .execute_batch(end)
            .map_err(|e| sqlite(&self.path, e))
    }

    /// Maps `scan` to `segment` in `generation`, replacing an earlier mapping.
    pub fn set_generation_scan(
        &self,
        generation: i64,
        scan: &str,
        segment: i64,
    ) -> Result<(), CatalogError> {
        self.conn
            .execute(
                "INSERT OR REPLACE INTO generation_scans (generation, scan, segment) VALUES (?1, ?2, ?3)",
                params![generation, scan, segment],
            )
            .map_err(|e| sqlite(&self.path, e))?;
        Ok(())
    }

    /// The scans of `generation` and their segments.
    pub fn generation_scans(&self, generation: i64) -> Result<Vec<(String, i64)>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare("SELECT scan, segment FROM generation_scans WHERE generation = ?1")
            .map_err(s)?;
        stmt.query_map([generation], |r| Ok((r.get(0)?, r.get(1)?)))
            .map_err(s)?
            .collect::<Result<_, _>>()
            .map_err(s)
    }

    /// The scans of `generation` with their segment files, by scan id.
    pub fn generation_segment_files(
        &self,
        generation: i64,
    ) -> Result<Vec<GenerationScan>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare(
                "SELECT g.scan, s.segment, s.file, s.checksum FROM generation_scans g JOIN segments s USING (segment)
                     WHERE g.generation = ?1 ORDER BY g.scan",
            )
            .map_err(s)?;
        stmt.query_map([generation], |r| {
            Ok(GenerationScan {
                scan: r.get(0)?,
                segment: r.get(1)?,
                file: r.get(2)?,
                checksum: r.get::<_, i64>(3)? as u32,
            })
        })
        .map_err(s)?
        .collect::<Result<_, _>>()
        .map_err(s)
    }

    /// Carries `scan` (its segment and its failures) over from `previous` into `generation`.
    pub fn carry_scan(
        &self,
        generation: i64,
        previous: i64,
        scan: &str,
        segment: i64,
    ) -> Result<(), CatalogError> {
        let s = |e| sqlite(&self.path, e);
        self.conn
            .execute(
                "INSERT INTO generation_scans (generation, scan, segment) VALUES (?1, ?2, ?3)",
                params![generation, scan, segment],
            )
            .map_err(s)?;
        self.conn
            .execute(
                "INSERT INTO failures (generation, scan, view, path, reason)
                     SELECT ?1, scan, view, path, reason FROM failures WHERE generation = ?2 AND scan = ?3",
                params![generation, previous, scan],
            )
            .map_err(s)?;
        Ok(())
    }

    /// Records that a view has no vector in `generation`.
    pub fn record_failure(&self, generation: i64, f: &Failure) -> Result<(), CatalogError> {
        self.conn
            .execute(
                "INSERT OR REPLACE INTO failures (generation, scan, view, path, reason) VALUES (?1, ?2, ?3, ?4, ?5)",
                params![generation, f.scan, f.view, f.path, f.reason],
            )
            .map_err(|e| sqlite(&self.path, e))?;
        Ok(())
    }

    /// The views without a vector in `generation`, by scan and view.
    pub fn failures(&self, generation: i64) -> Result<Vec<Failure>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare("SELECT scan, view, path, reason FROM failures WHERE generation = ?1 ORDER BY scan, view")
            .map_err(s)?;
        stmt.query_map([generation], |r| {
            Ok(Failure {
                scan: r.get(0)?,
                view: r.get(1)?,
                path: r.get(2)?,
                reason: r.get(3)?,
            })
        })
        .map_err(s)?
        .collect::<Result<_, _>>()
        .map_err(s)
    }

    /// Sets an index configuration value unless it is set already (the first generation
    /// fixes it).
    pub fn init_config_value(&self, key: &str, value: &str) -> Result<(), CatalogError> {
        self.conn
            .execute(
                "INSERT OR IGNORE INTO index_config (key, value) VALUES (?1, ?2)",
                params![key, value],
            )
            .map_err(|e| sqlite(&self.path, e))?;
        Ok(())
    }

    /// Sets an index configuration value, replacing the one there.
    pub fn set_config_value(&self, key: &str, value: &str) -> Result<(), CatalogError> {
        self.conn
            .execute(
                "INSERT OR REPLACE INTO index_config (key, value) VALUES (?1, ?2)",
                params![key, value],
            )
            .map_err(|e| sqlite(&self.path, e))?;
        Ok(())
    }

    /// One index configuration value.
    pub fn config_value(&self, key: &str) -> Result<Option<String>, CatalogError> {
        self.conn
            .query_row(
                "SELECT value FROM index_config WHERE key = ?1",
                [key],
                |r| r.get(0),
            )
            .optional()
            .map_err(|e| sqlite(&self.path, e))
    }

    /// Every index configuration value, by key.
    pub fn config_values(&self) -> Result<BTreeMap<String, String>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare("SELECT key, value FROM index_config")
            .map_err(s)?;
        stmt.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
            .map_err(s)?
            .collect::<Result<_, _>>()
            .map_err(s)
    }

    /// The model with this fingerprint, if recorded.
    pub fn model(&self, fingerprint: &str) -> Result<Option<ModelInfo>, CatalogError> {
        self.conn
            .query_row(
                "SELECT name, dim, logit_scale FROM models WHERE fingerprint = ?1",
                [fingerprint],
                |r| {
                    Ok(ModelInfo {
                        name: r.get(0)?,
                        fingerprint: fingerprint.to_string(),
                        dim: r.get::<_, i64>(1)? as usize,
                        logit_scale: r.get::<_, f64>(2)? as f32,
                    })
                },
            )
            .optional()
            .map_err(|e| sqlite(&self.path, e))
    }

    /// The stored vectors of those of `phrases` that have one for `model` (see
    /// `phrase_vectors` in schema.sql), by phrase; none from a catalog older than the table.
    /// A damaged row (not `dim` finite floats of norm 1) is never trusted: it counts as
    /// absent, so a suggestion encodes its phrase, and the next `vlloc index` of a building
    /// that asks about it replaces it (`vlloc verify` reports it).
    pub fn phrase_vectors(
        &self,
        model: &str,
        dim: usize,
        phrases: &[String],
    ) -> Result<HashMap<String, Vec<f32>>, CatalogError> {
        if self.user_version()? < PHRASE_VECTORS_SINCE {
            return Ok(HashMap::new());
        }
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare_cached("SELECT vector FROM phrase_vectors WHERE model = ?1 AND phrase = ?2")
            .map_err(s)?;
        let mut out = HashMap::new();
        for phrase in phrases {
            let Some(blob) = stmt
                .query_row(params![model, phrase], |r| r.get::<_, Vec<u8>>(0))
                .optional()
                .map_err(s)?
            else {
                continue;
            };
            let vector = le_floats(&blob);
            if blob.len() == dim * 4 && is_unit(&vector) {
                out.insert(phrase.clone(), vector);
            }
        }
        Ok(out)
    }

    /// How many phrase vectors the catalog holds for `model` (0 before the table).
    pub fn phrase_vector_count(&self, model: &str) -> Result<usize, CatalogError> {
        if self.user_version()? < PHRASE_VECTORS_SINCE {
            return Ok(0);
        }
        self.conn
            .query_row(
                "SELECT count(*) FROM phrase_vectors WHERE model = ?1",
                [model],
                |r| r.get::<_, i64>(0),
            )
            .map(|n| n as usize)
            .map_err(|e| sqlite(&self.path, e))
    }

    /// Stores `vectors` (phrase, L2-normalised vector) for `model`, replacing a row already
    /// there (the same phrase and model give the same vector, so this only mends a damaged
    /// one). Runs in the caller's transaction.
    pub fn store_phrase_vectors(
        &self,
        model: &str,
        vectors: &[(String, Vec<f32>)],
    ) -> Result<(), CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare_cached(
                "INSERT OR REPLACE INTO phrase_vectors (model, phrase, vector) VALUES (?1, ?2, ?3)",
            )
            .map_err(s)?;
        for (phrase, vector) in vectors {
            let blob: Vec<u8> = vector.iter().flat_map(|x| x.to_le_bytes()).collect();
            stmt.execute(params![model, phrase, blob]).map_err(s)?;
        }
        Ok(())
    }

    /// Marks `generation` committed now, with the run's summary.
    pub fn mark_committed(&self, generation: i64, summary: &str) -> Result<(), CatalogError> {
        self.conn
            .execute(
                "UPDATE generations SET state = 'committed', committed_at = strftime('%Y-%m-%dT%H:%M:%SZ', 'now'),
             summary = ?2 WHERE generation = ?1",
                params![generation, summary],
            )
            .map_err(|e| sqlite(&self.path, e))?;
        Ok(())
    }

    /// Marks `generation` aborted.
    pub fn mark_aborted(&self, generation: i64) -> Result<(), CatalogError> {
        self.conn
            .execute(
                "UPDATE generations SET state = 'aborted' WHERE generation = ?1",
                [generation],
            )
            .map_err(|e| sqlite(&self.path, e))?;
        Ok(())
    }

    /// The two newest committed generations (the live one and the previous), newest first.
    pub fn kept_generations(&self) -> Result<Vec<i64>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare("SELECT generation FROM generations WHERE state = 'committed' ORDER BY generation DESC LIMIT 2")
            .map_err(s)?;
        stmt.query_map([], |r| r.get(0))
            .map_err(s)?
            .collect::<Result<_, _>>()
            .map_err(s)
    }

    /// In one write transaction (`BEGIN IMMEDIATE`), forgets the scans and failures of the
    /// generations before `oldest_kept`, then every segment no generation maps a scan to.
    pub fn forget_generations_before(&self, oldest_kept: i64) -> Result<(), CatalogError> {
        let conn = &self.conn;
        let s = |e| sqlite(&self.path, e);
        conn.execute_batch("BEGIN IMMEDIATE").map_err(s)?;
        let cleanup = (|| {
            conn.execute(
                "DELETE FROM generation_scans WHERE generation < ?1",
                [oldest_kept],
            )?;
            conn.execute("DELETE FROM failures WHERE generation < ?1", [oldest_kept])?;
            conn.execute(
                "DELETE FROM segments WHERE segment NOT IN (SELECT segment FROM generation_scans)",
                [],
            )
        })();
        conn.execute_batch(if cleanup.is_ok() {
            "COMMIT"
        } else {
            "ROLLBACK"
        })
        .map_err(s)?;
        cleanup.map_err(s)?;
        Ok(())
    }

    /// The files of every segment still recorded, relative to the index directory.
    pub fn segment_files(&self) -> Result<BTreeSet<String>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self.conn.prepare("SELECT file FROM segments").map_err(s)?;
        stmt.query_map([], |r| r.get(0))
            .map_err(s)?
            .collect::<Result<_, _>>()
            .map_err(s)
    }

    /// Every generation and its state, oldest first (for tests).
    #[cfg(test)]
    pub(super) fn generation_states(&self) -> Result<Vec<(i64, String)>, CatalogError> {
        let s = |e| sqlite(&self.path, e);
        let mut stmt = self
            .conn
            .prepare("SELECT generation, state FROM generations ORDER BY generation")
            .map_err(s)?;
        stmt.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
            .map_err(s)?
            .collect::<Result<_, _>>()
            .map_err(s)
    }
}

fn live_generation(conn: &Connection) -> rusqlite::Result<Option<i64>> {
    conn.query_row(
        "SELECT max(generation) FROM generations WHERE state = 'committed'",
        [],
        |r| r.get(0),
    )
}

fn insert_scan(
    tx: &Connection,
    scan: &Scan,
    distances: &DistMatrix,
    hash: &str,
) -> rusqlite::Result<()> {
    tx.execute(
        "INSERT INTO scans (scan, records, views, edges, components, region_source, content_hash)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
        params![
            scan.id,
            scan.records as i64,
            scan.views.len() as i64,
            scan.edges.len() as i64,
            components(scan.views.len(), &scan.edges) as i64,
            scan.region_source.as_ref().map(|p| p.display().to_string()),
            hash
        ],
    )?;
    let mut stmt =
        tx.prepare("INSERT INTO levels (scan, level_index, label) VALUES (?1, ?2, ?3)")?;
    for l in &scan.levels {
        stmt.execute(params![scan.id, l.index, l.label])?;
    }
    let mut stmt = tx.prepare(
        "INSERT INTO regions (scan, region_index, level_index, code, x, y, z, xlo, ylo, zlo, xhi, yhi, zhi)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13)",
    )?;
    for r in &scan.regions {
        let [x, y, z] = r.position;
        let [a, b, c, d, e, f] = r.bbox;
        stmt.execute(params![
            scan.id,
            r.index,
            r.level,
            r.code.to_string(),
            x,
            y,
            z,
            a,
            b,
            c,
            d,
            e,
            f
        ])?;
    }
    let mut stmt = tx.prepare(
        "INSERT INTO objects (scan, ord, region_index, name, mpcat40, x, y, z, rx, ry, rz,
                              a0x, a0y, a0z, a1x, a1y, a1z)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16, ?17)",
    )?;
    for (ord, o) in scan.objects.iter().enumerate() {
        let [x, y, z] = o.position;
        let [rx, ry, rz] = o.half_extents.map_or([None; 3], |r| r.map(Some));
        let [[a, b, c], [d, e, f]] = o.axes.map_or([[None; 3]; 2], |a| a.map(|v| v.map(Some)));
        let region = o.region.map(|i| scan.regions[i].index);
        stmt.execute(params![
            scan.id, ord as i64, region, o.name, o.mpcat40, x, y, z, rx, ry, rz, a, b, c, d, e, f
        ])?;
    }
    let mut stmt = tx.prepare("INSERT INTO sight (scan, a, b) VALUES (?1, ?2, ?3)")?;
    for &(a, b) in &scan.sight {
        stmt.execute(params![scan.id, a as i64, b as i64])?;
    }
    let mut stmt = tx.prepare(
        "INSERT INTO views (scan, ord, view, record, x, y, z, height, region_index)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
    )?;
    for (ord, v) in scan.views.iter().enumerate() {
        let [x, y, z] = v.position;
        let region = v.region.map(|i| scan.regions[i].index);
        stmt.execute(params![
            scan.id,
            ord as i64,
            v.id,
            v.record as i64,
            x,
            y,
            z,
            v.height,
            region
        ])?;
    }
    let mut stmt = tx.prepare("INSERT INTO edges (scan, a, b, length) VALUES (?1, ?2, ?3, ?4)")?;
    for e in &scan.edges {
        stmt.execute(params![scan.id, e.a as i64, e.b as i64, e.length])?;
    }
    let blob: Vec<u8> = distances
        .as_slice()
        .iter()
        .flat_map(|d| d.to_le_bytes())
        .collect();
    tx.execute(
        "INSERT INTO distances (scan, n, unreachable_pairs, matrix) VALUES (?1, ?2, ?3, ?4)",
        params![
            scan.id,
            distances.len() as i64,
            distances.unreachable_pairs() as i64,
            blob
        ],
    )?;
    Ok(())
}

/// A digest of everything the catalog stores about a scan (not of file bytes, so
/// reformatting a file does not force a re-ingest).
pub fn content_hash(scan: &Scan) -> String {
    let mut h = Sha256::new();
    let mut put = |bytes: &[u8]| {
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(bytes);
    };
    put(scan.id.as_bytes());
    put(&(scan.records as u64).to_le_bytes());
    for v in &scan.views {
        put(v.id.as_bytes());
        put(&(v.record as u64).to_le_bytes());
        for x in v.position {
            put(&x.to_bits().to_le_bytes());
        }
        put(&v.height.map_or(u64::MAX, f64::to_bits).to_le_bytes());
        put(&v.region.map_or(u64::MAX, |r| r as u64).to_le_bytes());
    }
    for e in &scan.edges {
        put(&(e.a as u64).to_le_bytes());
        put(&(e.b as u64).to_le_bytes());
        put(&e.length.to_bits().to_le_bytes());
    }
    for l in &scan.levels {
        put(&l.index.to_le_bytes());
        put(l.label.as_deref().unwrap_or("\0").as_bytes());
    }
    for r in &scan.regions {
        put(&r.index.to_le_bytes());
        put(&r.level.unwrap_or(i64::MIN).to_le_bytes());
        put(r.code.to_string().as_bytes());
        for x in r.position.iter().chain(&r.bbox) {
            put(&x.to_bits().to_le_bytes());
        }
    }
    // Only when there are any: a scan without objects keeps the hash it had before objects
    // were stored, so that its metadata is not ingested again for nothing.
    for o in &scan.objects {
        put(&o.region.map_or(u64::MAX, |r| r as u64).to_le_bytes());
        put(o.name.as_deref().unwrap_or("\0").as_bytes());
        put(o.mpcat40.as_deref().unwrap_or("\0").as_bytes());
        for x in o.position {
            put(&x.to_bits().to_le_bytes());
        }
        // Likewise sizes and lines of sight, which schema 5 added: a scan stored before
        // them, read back without them, keeps its hash.
        if let Some(r) = o.half_extents {
            put(b"size");
            for x in r {
                put(&x.to_bits().to_le_bytes());
            }
        }
        // And schema 6's box axes.
        if let Some(axes) = o.axes {
            put(b"axes");
            for x in axes.iter().flatten() {
                put(&x.to_bits().to_le_bytes());
            }
        }
    }
    if !scan.sight.is_empty() {
        put(b"sight");
        for &(a, b) in &scan.sight {
            put(&(a as u64).to_le_bytes());
            put(&(b as u64).to_le_bytes());
        }
    }
    hex::encode(h.finalize())
}

/// SQLite's refusal to read a WAL database whose shared-memory file it may not create.
fn is_read_only_refusal(e: &rusqlite::Error) -> bool {
    matches!(
        e,
        rusqlite::Error::SqliteFailure(f, _)
            if matches!(f.code, rusqlite::ErrorCode::ReadOnly | rusqlite::ErrorCode::CannotOpen)
    )
}

/// Whether the catalog's WAL companions exist, i.e. some connection may have it open.
pub(crate) fn wal_files_exist(path: &Path) -> bool {
    ["-wal", "-shm"].iter().any(|suffix| {
        let mut name = path.as_os_str().to_owned();
        name.push(suffix);
        Path::new(&name).exists()
    })
}

/// `file:/abs/path?immutable=1`, with the path percent-encoded as SQLite's URI syntax needs.
pub(crate) fn immutable_uri(path: &Path) -> Result<String, CatalogError> {
    use percent_encoding::{AsciiSet, NON_ALPHANUMERIC, utf8_percent_encode};
    const PATH_BYTES: &AsciiSet = &NON_ALPHANUMERIC
        .remove(b'/')
        .remove(b'-')
        .remove(b'_')
        .remove(b'.')
        .remove(b'~');
    let absolute = std::path::absolute(path).map_err(|source| CatalogError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let text = absolute.to_str().ok_or_else(|| CatalogError::Corrupt {
        path: path.to_path_buf(),
        reason: "the path is not UTF-8, which SQLite's read-only URI needs".into(),
    })?;
    Ok(format!(
        "file:{}?immutable=1",
        utf8_percent_encode(text, PATH_BYTES)
    ))
}

/// Every value finite and the norm 1 (to 1e-3): an L2-normalised vector as the encoder
/// gives it.
pub(crate) fn is_unit(vector: &[f32]) -> bool {
    is_unit_within(vector, 1e-3)
}

/// [`is_unit`] to `tolerance` (f16 rows hold the norm to about 1e-3 only).
pub(crate) fn is_unit_within(vector: &[f32], tolerance: f32) -> bool {
    vector.iter().all(|x| x.is_finite()) && (norm(vector) - 1.0).abs() <= tolerance
}

/// The L2 norm of `vector`.
pub(crate) fn norm(vector: &[f32]) -> f32 {
    vector.iter().map(|x| x * x).sum::<f32>().sqrt()
}

/// `bytes` as little-endian f32s (a trailing partial float is dropped).
pub(crate) fn le_floats(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

fn sqlite(path: &Path, source: rusqlite::Error) -> CatalogError {
    CatalogError::Sqlite {
        path: path.to_path_buf(),
        source,
    }
}

/// The rows `start..start + count` of a segment_views row; `None` for numbers no writer
/// stores (negative, or past the end of numbers).
fn row_range(start: i64, count: i64) -> Option<Range<usize>> {
    let start = usize::try_from(start).ok()?;
    Some(start..start.checked_add(usize::try_from(count).ok()?)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::connectivity::parse_connectivity;
    use crate::dataset::house::parse_house;

    const CONNECTIVITY: &str = r#"[{"image_id":"0a1b2c3d4e5f60718293a4b5c6d7e8f9","pose":[1,0,0,0.5,0,0,1,-1.2,0,-1,0,1.5,0,0,0,1],"included":true,"visible":[false,true,true],"unobstructed":[false,true,false],"height":1.52},
 {"image_id":"ffeeddccbbaa99887766554433221100","pose":[0,0,1,2.5,-1,0,0,-1.2,0,-1,0,1.6,0,0,0,1],"included":true,"visible":[true,false,false],"unobstructed":[true,false,true],"height":1.55},
 {"image_id":"123456789abcdef0123456789abcdef0","pose":[1,0,0,2.6,0,0,1,-1.1,0,-1,0,1.6,0,0,0,1],"included":false,"visible":[true,false,false],"unobstructed":[false,true,false],"height":1.50}]"#;
    const HOUSE: &str = "ASCII 1.1
H  -  -  0 3 0 0 0 0 0 2 0  1  0 0 0 0 0  -3.2 -4.1 -0.05  6.8 5.3 2.9  0 0 0 0 0
L  0  2  -  1.6 0.6 0  -3.2 -4.1 -0.05  6.8 5.3 2.9  0 0 0 0 0
R  0 0  0 0  k  0.6 -1.5 0.01  -0.9 -4 0.01  2 1 2.6  2.59  0 0 0 0
R  1 0  0 0  h  4.4 0.6 0.02  2 -4 0.02  6.8 5.3 2.9  2.88  0 0 0 0
P  0a1b2c3d4e5f60718293a4b5c6d7e8f9  0 0  0  0.5 -1.2 1.5  0 0 0 0 0
P  ffeeddccbbaa99887766554433221100  1 1  0  2.5 -1.2 1.6  0 0 0 0 0
P  123456789abcdef0123456789abcdef0  2 -1  0  2.6 -1.1 1.6  0 0 0 0 0
C  0 7 coffee#table 5 table  0 0 0 0 0
O  0 1 0  4 0.5 0.6  1 0 0  0 1 0  0.7 0.4 0.5  0 0 0 0 0 0 0 0
O  1 -1 -1  1 1 1  1 0 0  0 1 0  0.1 0.1 0.1  0 0 0 0 0 0 0 0
";

    fn example_scan() -> Scan {
        let records = parse_connectivity(CONNECTIVITY, Path::new("c.json")).unwrap();
        let house = parse_house(HOUSE, Path::new("s.house")).unwrap();
        Scan::from_records(
            "EXAMPLE0000",
            &records,
            Some((house, PathBuf::from("s.house"))),
        )
    }

    #[test]
    fn migrations_are_numbered_and_applied_once() {
        let m = migrations();
        assert_eq!(m[0].0, 1);
        assert!(m.windows(2).all(|w| w[1].0 == w[0].0 + 1));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("catalog.sqlite");
        let c = Catalog::open(&path).unwrap();
        assert_eq!(c.user_version().unwrap(), schema_version());
        drop(c);
        let c = Catalog::open(&path).unwrap();
        let labels: i64 = c
            .conn
            .query_row("SELECT count(*) FROM region_labels", [], |r| r.get(0))
            .unwrap();
        assert_eq!(labels as usize, REGION_LABELS.len());
        let mode: String = c
            .conn
            .query_row("PRAGMA journal_mode", [], |r| r.get(0))
            .unwrap();
        assert_eq!(mode, "wal");
    }

    #[test]
    fn read_only_opening_refuses_what_only_a_writer_could_fix_and_writes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("catalog.sqlite");
        let e = Catalog::open_read_only(&path).err().unwrap().to_string();
        assert!(
            e.contains("catalog.sqlite") && e.contains("No such file"),
            "{e}"
        );
        Catalog::open(&path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let c = Catalog::open_read_only(&path).unwrap();
        assert_eq!(c.user_version().unwrap(), schema_version());
        drop(c);
        assert_eq!(std::fs::read(&path).unwrap(), bytes);
        Catalog::open(&path)
            .unwrap()
            .conn
            .pragma_update(None, "user_version", 1)
            .unwrap();
        let e = Catalog::open_read_only(&path).err().unwrap().to_string();
        assert!(
            e.contains("version 1 is older") && e.contains("vlloc index"),
            "{e}"
        );
        std::fs::write(&path, b"").unwrap();
        let e = Catalog::open_read_only(&path).err().unwrap().to_string();
        assert!(e.contains("empty (0 bytes)"), "{e}");
    }

    #[test]
    fn the_immutable_uri_escapes_what_sqlite_would_read_as_syntax() {
        let uri = immutable_uri(Path::new("/a b/c?d#e%f.sqlite")).unwrap();
        assert_eq!(uri, "file:/a%20b/c%3Fd%23e%25f.sqlite?immutable=1");
    }

    #[test]
    fn phrase_vectors_round_trip_and_a_damaged_row_counts_as_absent_until_mended() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("catalog.sqlite");
        let mut c = Catalog::open(&path).unwrap();
        let model = ModelInfo {
            name: "m".into(),
            fingerprint: "f".repeat(64),
            dim: 2,
            logit_scale: 100.0,
        };
        c.begin_generation(&model).unwrap();
        let fp = &model.fingerprint;
        let v = vec![("a mirror".to_string(), vec![0.6, 0.8])];
        c.store_phrase_vectors(fp, &v).unwrap();
        let asked = ["a mirror".to_string(), "a sofa".to_string()];
        let got = c.phrase_vectors(fp, 2, &asked).unwrap();
        assert_eq!(got.len(), 1, "only what is stored");
        assert_eq!(got["a mirror"], vec![0.6, 0.8]);
        let other = c.phrase_vectors(&"0".repeat(64), 2, &asked).unwrap();
        assert!(other.is_empty(), "another model's");
        // A damaged row (another length, not finite, not of norm 1) counts as absent, and
        // storing the phrase again mends it.
        assert!(c.phrase_vectors(fp, 3, &asked).unwrap().is_empty());
        for damaged in [vec![f32::NAN, 1.0], vec![0.6, 0.9]] {
            let row = [("a mirror".to_string(), damaged)];
            c.store_phrase_vectors(fp, &row).unwrap();
            assert!(c.phrase_vectors(fp, 2, &asked).unwrap().is_empty());
        }
        c.store_phrase_vectors(fp, &v).unwrap();
        assert_eq!(c.phrase_vectors(fp, 2, &asked).unwrap()["a mirror"], v[0].1);
        // A reader reads a catalog of the schema before the table, which has none.
        drop(c);
        let c = Catalog::open(&path).unwrap();
        // Undoes migrations 6, 5 and 4.
        c.conn.execute_batch(SCHEMA_6_TO_5).unwrap();
        c.conn.execute_batch(SCHEMA_5_TO_4).unwrap();
        c.conn.execute_batch("DROP TABLE phrase_vectors").unwrap();
        c.conn.pragma_update(None, "user_version", 3).unwrap();
        drop(c);
        let r = Catalog::open_read_only(&path).unwrap();
        assert!(r.phrase_vectors(fp, 2, &asked).unwrap().is_empty());
        assert!(r.all_phrase_vectors().unwrap().is_empty());
        drop(r);
        // And a writer upgrades it.
        let c = Catalog::open(&path).unwrap();
        assert_eq!(c.user_version().unwrap(), schema_version());
        c.store_phrase_vectors(fp, &v).unwrap();
        assert_eq!(c.phrase_vectors(fp, 2, &asked).unwrap().len(), 1);
    }

    /// Undoes migration 6.
    const SCHEMA_6_TO_5: &str = "ALTER TABLE objects DROP COLUMN a0x;
        ALTER TABLE objects DROP COLUMN a0y; ALTER TABLE objects DROP COLUMN a0z;
        ALTER TABLE objects DROP COLUMN a1x; ALTER TABLE objects DROP COLUMN a1y;
        ALTER TABLE objects DROP COLUMN a1z;";

    /// Undoes migration 5.
    const SCHEMA_5_TO_4: &str = "DROP TABLE sight; ALTER TABLE objects DROP COLUMN rx;
        ALTER TABLE objects DROP COLUMN ry; ALTER TABLE objects DROP COLUMN rz;";

    /// Stores `scan`, turns the catalog back into schema `version` with `undo` (the stored
    /// hash rehashed as that schema hashed `as_stored`), then checks that it reads as
    /// `as_stored` and that the next writer upgrades it and stores all of `scan` again.
    fn reads_as_an_older_schema_then_upgrades(
        scan: &Scan,
        as_stored: &Scan,
        undo: &[&str],
        version: u32,
    ) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("catalog.sqlite");
        let d = DistMatrix::shortest_paths(scan.views.len(), &scan.edges);
        let mut c = Catalog::open(&path).unwrap();
        c.ingest_scan(scan, &d).unwrap();
        for sql in undo {
            c.conn.execute_batch(sql).unwrap();
        }
        c.conn
            .execute(
                "UPDATE scans SET content_hash = ?1",
                [content_hash(as_stored)],
            )
            .unwrap();
        c.conn.pragma_update(None, "user_version", version).unwrap();
        drop(c);
        let r = Catalog::open_read_only(&path).unwrap();
        assert_eq!(&r.load_scan("EXAMPLE0000").unwrap().unwrap(), as_stored);
        drop(r);
        let mut c = Catalog::open(&path).unwrap();
        assert_eq!(c.user_version().unwrap(), schema_version());
        assert_eq!(c.ingest_scan(scan, &d).unwrap(), Ingested::Replaced);
        assert_eq!(&c.load_scan("EXAMPLE0000").unwrap().unwrap(), scan);
    }

    #[test]
    fn a_catalog_from_before_sizes_and_sight_reads_without_them_and_upgrades() {
        let scan = example_scan();
        // As schema 4 stored it: without them, and hashed without them.
        let mut stripped = scan.clone();
        stripped.sight.clear();
        stripped.objects.iter_mut().for_each(|o| {
            o.half_extents = None;
            o.axes = None;
        });
        reads_as_an_older_schema_then_upgrades(
            &scan,
            &stripped,
            &[SCHEMA_6_TO_5, SCHEMA_5_TO_4],
            4,
        );
    }

    #[test]
    fn a_catalog_from_before_box_axes_reads_every_box_aligned_and_upgrades() {
        let scan = example_scan();
        assert!(scan.objects.iter().all(|o| o.axes.is_some()));
        let mut stripped = scan.clone();
        stripped.objects.iter_mut().for_each(|o| o.axes = None);
        reads_as_an_older_schema_then_upgrades(&scan, &stripped, &[SCHEMA_6_TO_5], 5);
    }

    #[test]
    fn newer_schema_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("catalog.sqlite");
        Catalog::open(&path)
            .unwrap()
            .conn
            .pragma_update(None, "user_version", 99)
            .unwrap();
        let e = Catalog::open(&path).err().unwrap().to_string();
        assert!(e.contains("schema version 99 is newer"), "{e}");
    }

    #[test]
    fn ingest_is_idempotent_and_round_trips() {
        let scan = example_scan();
        let d = DistMatrix::shortest_paths(scan.views.len(), &scan.edges);
        let mut c = Catalog::open_in_memory().unwrap();
        assert_eq!(c.ingest_scan(&scan, &d).unwrap(), Ingested::Inserted);
        assert_eq!(c.ingest_scan(&scan, &d).unwrap(), Ingested::Unchanged);
        let back = c.load_scan("EXAMPLE0000").unwrap().unwrap();
        assert_eq!(back, scan);
        assert_eq!(back.objects.len(), 2, "the objects round-trip");
        assert_eq!(back.objects[0].region, Some(1));
        assert_eq!(back.objects[0].name.as_deref(), Some("coffee table"));
        assert_eq!(back.objects[1].mpcat40, None);
        assert_eq!(back.objects[0].half_extents, Some([0.7, 0.4, 0.5]));
        assert_eq!(
            back.sight,
            vec![(0, 1)],
            "the excluded record's sight is left out"
        );
        assert_eq!(c.distances("EXAMPLE0000").unwrap().unwrap(), d);
        // A damaged n (negative, too large to square) is a corrupt row, not a panic.
        for n in [-1i64, i64::MAX] {
            c.conn.execute("UPDATE distances SET n = ?1", [n]).unwrap();
            let e = c.distances("EXAMPLE0000").unwrap_err().to_string();
            assert!(e.contains("distance matrix of scan EXAMPLE0000"), "{e}");
        }
        c.conn
            .execute("UPDATE distances SET n = ?1", [d.len() as i64])
            .unwrap();
        let without = |what: fn(&mut Scan)| {
            let mut other = scan.clone();
            what(&mut other);
            content_hash(&other)
        };
        let hash = content_hash(&scan);
        assert_ne!(without(|s| s.sight.clear()), hash, "sight is content");
        let sizeless = without(|s| s.objects[0].half_extents = None);
        assert_ne!(sizeless, hash, "sizes are content");
        let unturned = without(|s| s.objects[0].axes = None);
        assert_ne!(unturned, hash, "axes are content");
        assert_eq!(
            back.objects[0].axes,
            Some([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        );
        assert_ne!(without(|s| s.objects.clear()), hash, "objects are content");
        let mut changed = scan.clone();
        changed.views[0].position[0] += 1.0;
        assert_eq!(c.ingest_scan(&changed, &d).unwrap(), Ingested::Replaced);
        let views: i64 = c
            .conn
            .query_row("SELECT count(*) FROM views", [], |r| r.get(0))
            .unwrap();
        assert_eq!(views, 2, "replacing leaves no stale rows");
        assert_eq!(c.scan_ids().unwrap(), vec!["EXAMPLE0000".to_string()]);
        assert!(c.load_scan("nope").unwrap().is_none());
    }
}
