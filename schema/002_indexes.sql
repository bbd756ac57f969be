-- Indexes and views created after the bulk load (faster than indexing during inserts).
CREATE INDEX gsnodes_coarse ON gsnodes (coarse_id);
CREATE INDEX gsnodes_landcover ON gsnodes (landcover);
CREATE INDEX gsnodes_grade_bin ON gsnodes (grade_bin);
CREATE INDEX memberships_hyperedge ON memberships (hyperedge_id);

-- Named view of the GSNodes with their class name, for people reading the store.
CREATE VIEW gsnodes_named AS
SELECT n.*, c.name AS landcover_name
FROM gsnodes n JOIN landcover_classes c USING (landcover);

-- One row per blocked cell, with its GSNode (blocked_runs holds the state).
CREATE VIEW blocked_cells AS
SELECT b.cell_id, l.gsnode_id AS node_id, b.seq
FROM (SELECT unnest(range(cell_lo, cell_hi)) AS cell_id, seq FROM blocked_runs) b
JOIN layers l ON l.cell_id = b.cell_id;

-- One row per changed cell (change_cell_runs holds the rows).
CREATE VIEW change_cells AS
SELECT seq, unnest(range(cell_lo, cell_hi)) AS cell_id, attribute, old_value, new_value
FROM change_cell_runs;

-- One row per changed GSNode or directed edge (change_node_groups / change_edge_groups hold
-- the rows; the lists of one group unnest side by side).
CREATE VIEW change_nodes AS
SELECT seq, unnest(node_ids) AS node_id, attribute, old_value, new_value
FROM change_node_groups;

CREATE VIEW change_edges AS
SELECT seq, unnest(src_ids) AS src, unnest(dst_ids) AS dst, attribute, old_value, new_value
FROM change_edge_groups;
