-- HOPHY store, schema version 1.
-- One map per store file.  Cell layers, the GSNode / Coarse Region hierarchy, typed hyperedge
-- memberships, agent specs and the changelog.  Every table here is part of the documented SQL
-- interface; see README.md "SQL interface".

CREATE TABLE schema_version (
    version     INTEGER NOT NULL,
    written_by  VARCHAR NOT NULL,          -- library version that created the store
    created_at  TIMESTAMP NOT NULL
);

CREATE TABLE maps (
    map_name      VARCHAR NOT NULL,
    crs           VARCHAR NOT NULL,        -- store CRS (metric), as rasterio writes it
    height        INTEGER NOT NULL,        -- rows
    width         INTEGER NOT NULL,        -- columns
    cell_size_m   DOUBLE NOT NULL,
    t_a DOUBLE NOT NULL, t_b DOUBLE NOT NULL, t_c DOUBLE NOT NULL,   -- affine: x = a*col + b*row + c
    t_d DOUBLE NOT NULL, t_e DOUBLE NOT NULL, t_f DOUBLE NOT NULL,   --         y = d*col + e*row + f
    xmin DOUBLE, ymin DOUBLE, xmax DOUBLE, ymax DOUBLE,
    valid_cells   BIGINT NOT NULL,
    a_fine        INTEGER NOT NULL,        -- build parameters (paper §III)
    alpha_f       INTEGER NOT NULL,
    alpha_c       INTEGER NOT NULL,
    a_min         INTEGER NOT NULL,
    preset        VARCHAR NOT NULL,
    build_seconds DOUBLE NOT NULL,
    built_at      TIMESTAMP NOT NULL,
    source        VARCHAR NOT NULL         -- JSON: input files, checksums, legend, methods
);

-- The cell rasters, one row per cell in row-major order (cell_id = row * width + col).
CREATE TABLE layers (
    cell_id     BIGINT NOT NULL,
    cell_row    INTEGER NOT NULL,
    cell_col    INTEGER NOT NULL,
    valid       BOOLEAN NOT NULL,
    elevation_m REAL,                      -- NULL where invalid
    landcover   UTINYINT NOT NULL,         -- HOPHY class 1..8, 0 where invalid
    grade_pct   REAL,
    roughness   REAL,                      -- metres
    label       UTINYINT NOT NULL,         -- joint label 1..25, 0 where invalid
    gsnode_id   INTEGER NOT NULL           -- -1 where invalid
);

CREATE TABLE landcover_classes (
    landcover   UTINYINT PRIMARY KEY,
    name        VARCHAR NOT NULL
);

CREATE TABLE coarse_regions (
    coarse_id   INTEGER PRIMARY KEY,
    label       UTINYINT NOT NULL,         -- majority joint label of the coarse polygon
    area_cells  INTEGER NOT NULL,
    n_gsnodes   INTEGER NOT NULL,
    centroid_x  DOUBLE NOT NULL,
    centroid_y  DOUBLE NOT NULL
);

CREATE TABLE gsnodes (
    node_id         INTEGER PRIMARY KEY,
    coarse_id       INTEGER NOT NULL,
    label           UTINYINT NOT NULL,
    landcover       UTINYINT NOT NULL,
    grade_bin       UTINYINT NOT NULL,     -- 0: [0,10] %, 1: (10,20] %, 2: (20,35] %, 3: > 35 %
    area_cells      INTEGER NOT NULL,
    mean_elev_m     REAL NOT NULL,
    centroid_x      DOUBLE NOT NULL,       -- store CRS
    centroid_y      DOUBLE NOT NULL,
    bbox_row0       INTEGER NOT NULL,
    bbox_col0       INTEGER NOT NULL,
    bbox_row1       INTEGER NOT NULL,      -- exclusive
    bbox_col1       INTEGER NOT NULL,      -- exclusive
    geometry        BLOB,                  -- WKB polygon in the store CRS
    agent_mask      UBIGINT NOT NULL,      -- bit agents.bit set: node in that agent's feasible set
                                           -- (its hyperedge); clear: the agent may not enter its cells
    -- context state (changed only through update operators, recorded in the changelog)
    friction_factor DOUBLE NOT NULL DEFAULT 1.0,   -- multiplier on base friction; 1.0 dry
    weather         VARCHAR NOT NULL DEFAULT 'dry',
    feasible        BOOLEAN NOT NULL DEFAULT true, -- false: left out of the abstract search
    blocked_cells   INTEGER NOT NULL DEFAULT 0
);

CREATE TABLE gsnode_edges (
    src             INTEGER NOT NULL,
    dst             INTEGER NOT NULL,
    boundary_cells  INTEGER NOT NULL,      -- 8-adjacent cell pairs between src and dst
    feasible        BOOLEAN NOT NULL DEFAULT true
);

CREATE TABLE coarse_edges (
    src             INTEGER NOT NULL,
    dst             INTEGER NOT NULL,
    boundary_cells  INTEGER NOT NULL
);

CREATE TABLE hyperedges (
    hyperedge_id    INTEGER PRIMARY KEY,
    type            VARCHAR NOT NULL,      -- terrain | agent | weather | blockage
    key             VARCHAR NOT NULL,      -- e.g. 'landcover=forest', 'grade_bin=1', 'agent=jackal'
    params          VARCHAR NOT NULL,      -- JSON
    created_seq     BIGINT NOT NULL        -- changelog seq that created it (0 = build)
);

CREATE TABLE memberships (
    hyperedge_id    INTEGER NOT NULL,
    node_id         INTEGER NOT NULL
);

CREATE TABLE agents (
    name              VARCHAR PRIMARY KEY,
    bit               INTEGER NOT NULL,    -- bit in gsnodes.agent_mask
    vehicle_class     VARCHAR NOT NULL,
    max_grade_pct     DOUBLE NOT NULL,
    target_speed_mps  DOUBLE NOT NULL,
    mass_kg           DOUBLE NOT NULL,
    allowed_classes   VARCHAR[] NOT NULL,
    rolling_factor    DOUBLE NOT NULL,
    traction_factor   DOUBLE NOT NULL,
    clearance_m       DOUBLE NOT NULL,
    power_w           DOUBLE NOT NULL,
    description       VARCHAR NOT NULL
);

-- Cells currently blocked (the blockage operator's state), as runs of consecutive cell ids
-- [cell_lo, cell_hi); the view blocked_cells (002_indexes.sql) lists them one per row.
CREATE TABLE blocked_runs (
    cell_lo     BIGINT NOT NULL,
    cell_hi     BIGINT NOT NULL,           -- exclusive
    seq         BIGINT NOT NULL            -- changelog seq that blocked them
);

-- One row per committed update operator; seq 0 is the build.
CREATE TABLE changelog (
    seq         BIGINT PRIMARY KEY,
    applied_at  TIMESTAMP NOT NULL,
    operator    VARCHAR NOT NULL,          -- build | rain | block | clear | agent | relabel | ...
    kind        VARCHAR NOT NULL,          -- build | cost | feasibility | relabel
    params      VARCHAR NOT NULL,          -- JSON
    n_nodes     INTEGER NOT NULL,          -- distinct GSNodes changed
    n_edges     INTEGER NOT NULL,          -- distinct directed edges changed
    n_cells     INTEGER NOT NULL,          -- distinct cells changed
    elapsed_ms  DOUBLE NOT NULL
);

-- The change rows each operator produced (old and new values, so every change set inverts),
-- grouped by (attribute, old, new): one row per group with its ids as lists (a whole-map rain
-- is a group per land-cover class plus one for the weather).  The views change_nodes and change_edges
-- (002_indexes.sql) list them one per node or edge.
CREATE TABLE change_node_groups (
    seq         BIGINT NOT NULL,
    attribute   VARCHAR NOT NULL,
    old_value   DOUBLE,
    new_value   DOUBLE,
    node_ids    INTEGER[] NOT NULL         -- ascending
);

CREATE TABLE change_edge_groups (
    seq         BIGINT NOT NULL,
    attribute   VARCHAR NOT NULL,
    old_value   DOUBLE,
    new_value   DOUBLE,
    src_ids     INTEGER[] NOT NULL,        -- edge i is (src_ids[i], dst_ids[i]), ascending
    dst_ids     INTEGER[] NOT NULL
);

-- Cell changes as runs of consecutive cell ids [cell_lo, cell_hi) sharing attribute, old and
-- new value; the view change_cells (002_indexes.sql) lists them one per cell.
CREATE TABLE change_cell_runs (
    seq         BIGINT NOT NULL,
    cell_lo     BIGINT NOT NULL,
    cell_hi     BIGINT NOT NULL,           -- exclusive
    attribute   VARCHAR NOT NULL,
    old_value   DOUBLE,
    new_value   DOUBLE
);
