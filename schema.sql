-- The vlloc catalog (catalog.sqlite in an index directory).
--
-- Migrations are applied in order by the binary, inside one transaction each, and the
-- number of the last one applied is stored in PRAGMA user_version. A released migration
-- is never edited: changes go into a new `-- migration N` section at the end.
--
-- Units: metres, world frame z up (Matterport3D). Views are numbered per scan by `ord`,
-- their position in the connectivity file among included views: this is catalog order,
-- the order of the scan's rows in the vector store and of its distance matrix.

-- migration 1
CREATE TABLE region_labels (
    code TEXT PRIMARY KEY,          -- Matterport one-character label code
    name TEXT NOT NULL              -- room type in words
) STRICT;

CREATE TABLE scans (
    scan TEXT PRIMARY KEY,
    records INTEGER NOT NULL,       -- connectivity records, included or not
    views INTEGER NOT NULL,         -- included views
    edges INTEGER NOT NULL,         -- undirected navigable edges
    components INTEGER NOT NULL,    -- connected components over included views
    region_source TEXT,             -- the .house / panorama_to_region.txt read, NULL without
    content_hash TEXT NOT NULL,     -- sha256 of the ingested content: re-ingesting is a no-op
    ingested_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%SZ', 'now'))
) STRICT;

CREATE TABLE levels (
    scan TEXT NOT NULL REFERENCES scans(scan) ON DELETE CASCADE,
    level_index INTEGER NOT NULL,
    label TEXT,
    PRIMARY KEY (scan, level_index)
) STRICT;

CREATE TABLE regions (
    scan TEXT NOT NULL REFERENCES scans(scan) ON DELETE CASCADE,
    region_index INTEGER NOT NULL,  -- as in the .house file; "same room" compares these
    level_index INTEGER,            -- NULL = no level
    code TEXT NOT NULL,             -- label code, '-' = unlabeled
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
    xlo REAL NOT NULL, ylo REAL NOT NULL, zlo REAL NOT NULL,
    xhi REAL NOT NULL, yhi REAL NOT NULL, zhi REAL NOT NULL,
    PRIMARY KEY (scan, region_index)
) STRICT;

CREATE TABLE views (
    scan TEXT NOT NULL REFERENCES scans(scan) ON DELETE CASCADE,
    ord INTEGER NOT NULL,           -- catalog order within the scan, 0-based
    view TEXT NOT NULL,             -- view id (connectivity image_id)
    record INTEGER NOT NULL,        -- index of its record in the connectivity file
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
    height REAL,                    -- camera height above the floor, when known
    region_index INTEGER,           -- NULL = no room
    PRIMARY KEY (scan, ord),
    UNIQUE (scan, view)
) STRICT;

CREATE TABLE edges (
    scan TEXT NOT NULL REFERENCES scans(scan) ON DELETE CASCADE,
    a INTEGER NOT NULL,             -- view ord, a < b
    b INTEGER NOT NULL,
    length REAL NOT NULL,           -- 3-D Euclidean metres
    PRIMARY KEY (scan, a, b)
) STRICT;

-- All-pairs shortest-path distances, stored beside the rows they describe so that they
-- commit atomically with them. matrix = n*n little-endian f32, row-major in `ord` order,
-- +infinity = unreachable (different connected components).
CREATE TABLE distances (
    scan TEXT PRIMARY KEY REFERENCES scans(scan) ON DELETE CASCADE,
    n INTEGER NOT NULL,
    unreachable_pairs INTEGER NOT NULL,
    matrix BLOB NOT NULL
) STRICT;

-- The CLIP model an index was built with; an index refuses vectors from another.
CREATE TABLE models (
    fingerprint TEXT PRIMARY KEY,   -- content hash of the model files
    name TEXT NOT NULL,
    dim INTEGER NOT NULL,
    logit_scale REAL NOT NULL,
    created_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%SZ', 'now'))
) STRICT;

-- Index generations: a run writes one and commits it atomically; readers use the last
-- committed one.
CREATE TABLE generations (
    generation INTEGER PRIMARY KEY,
    state TEXT NOT NULL CHECK (state IN ('building', 'committed', 'aborted')),
    model TEXT REFERENCES models(fingerprint),
    started_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%SZ', 'now')),
    committed_at TEXT,
    summary TEXT                    -- JSON summary of the run
) STRICT;

-- migration 2
-- Vectors. Each scan's vectors live in an immutable segment file under vectors/, written
-- once and never modified. A generation maps every indexed scan to one segment; committing
-- a generation is one transaction (scan metadata, mapping, state), so a reader, which reads
-- everything it needs inside one read transaction, sees either the old or the new generation.
CREATE TABLE index_config (
    key TEXT PRIMARY KEY,           -- model, view_mode, vectors_per_view, dtype
    value TEXT NOT NULL
) STRICT;

CREATE TABLE segments (
    segment INTEGER PRIMARY KEY,
    scan TEXT NOT NULL,
    file TEXT NOT NULL UNIQUE,      -- relative to the index directory
    generation INTEGER NOT NULL REFERENCES generations(generation),  -- the run that wrote it
    rows INTEGER NOT NULL,
    checksum INTEGER NOT NULL       -- CRC-32 of the body, as in the file header
) STRICT;

-- One line per view of the segment's scan, in catalog order; row_count = 0: no vector.
CREATE TABLE segment_views (
    segment INTEGER NOT NULL REFERENCES segments(segment) ON DELETE CASCADE,
    ord INTEGER NOT NULL,
    view TEXT NOT NULL,
    content_hash TEXT,              -- sha256 of the view's image files; NULL = no image
    row_start INTEGER NOT NULL,
    row_count INTEGER NOT NULL,
    PRIMARY KEY (segment, ord)
) STRICT;
CREATE INDEX segment_views_by_hash ON segment_views(content_hash);

CREATE TABLE generation_scans (
    generation INTEGER NOT NULL REFERENCES generations(generation),
    scan TEXT NOT NULL,
    segment INTEGER NOT NULL REFERENCES segments(segment),
    PRIMARY KEY (generation, scan)
) STRICT;

-- Views a run could not give a vector (missing, corrupt or truncated image), per generation.
CREATE TABLE failures (
    generation INTEGER NOT NULL REFERENCES generations(generation),
    scan TEXT NOT NULL,
    view TEXT NOT NULL,
    path TEXT,
    reason TEXT NOT NULL,
    PRIMARY KEY (generation, scan, view)
) STRICT;

-- migration 3
-- The annotated objects of a scan's .house file (its O records, with their C record's
-- names): the building's own record of what is in each room, which the conversation uses
-- to tell whether a view is likely to show a named thing. A scan without them has none.
CREATE TABLE objects (
    scan TEXT NOT NULL REFERENCES scans(scan) ON DELETE CASCADE,
    ord INTEGER NOT NULL,           -- position among the file's O records, 0-based
    region_index INTEGER,           -- as in the .house file; NULL = in no region
    name TEXT,                      -- category_mapping_name ("coffee table"); NULL = none
    mpcat40 TEXT,                   -- mpcat40 category ("table"); NULL = none
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
    PRIMARY KEY (scan, ord)
) STRICT;

-- migration 4
-- The text vectors of the phrases vlloc's questions ask about ("a mirror", "a kitchen"):
-- the vocabulary of each indexed building, encoded once by `vlloc index` (or `vlloc merge
-- --model`) with the index's model, so that a suggestion scores stored vectors instead of
-- running the text tower. A vector is a function of the model and the phrase alone, so
-- rows are keyed by both and shared between scans; a run rewrites only a damaged one. A
-- phrase without a usable row is encoded when it is first asked about.
CREATE TABLE phrase_vectors (
    model TEXT NOT NULL REFERENCES models(fingerprint),
    phrase TEXT NOT NULL,
    vector BLOB NOT NULL,           -- dim little-endian f32, L2-normalised
    PRIMARY KEY (model, phrase)
) STRICT;

-- migration 5
-- What tells whether a named thing is in view from a panorama, beyond its room: each
-- object's size (its O record's box radii, metres; NULL where the record has none) and the
-- connectivity file's lines of sight between panoramas (`visible`), which say through which
-- doorways a view looks into another room. A catalog of an older schema has neither; its
-- readers do without them (the curves then weigh only whether a thing is in the view's
-- room, how near, and how large a default box looks).
ALTER TABLE objects ADD COLUMN rx REAL;
ALTER TABLE objects ADD COLUMN ry REAL;
ALTER TABLE objects ADD COLUMN rz REAL;
CREATE TABLE sight (
    scan TEXT NOT NULL REFERENCES scans(scan) ON DELETE CASCADE,
    a INTEGER NOT NULL CHECK (a >= 0),  -- view ords
    b INTEGER NOT NULL CHECK (b > a),
    PRIMARY KEY (scan, a, b)
) STRICT, WITHOUT ROWID;

-- migration 6
-- Which way each object's box faces: its O record's first two axes (unit vectors; the
-- third is their cross product), along which its radii run. A flat thing on a wall (a
-- picture, a window) looks large from across the room and is a sliver from beside it. NULL
-- where the record has no radii or its axes span no plane; a catalog of an older schema
-- has none, and its readers take every box as aligned with the building's x, y and z.
ALTER TABLE objects ADD COLUMN a0x REAL;
ALTER TABLE objects ADD COLUMN a0y REAL;
ALTER TABLE objects ADD COLUMN a0z REAL;
ALTER TABLE objects ADD COLUMN a1x REAL;
ALTER TABLE objects ADD COLUMN a1y REAL;
ALTER TABLE objects ADD COLUMN a1z REAL;
