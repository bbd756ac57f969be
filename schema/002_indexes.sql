-- Indexes and views created after the bulk load (faster than indexing during inserts).
CREATE INDEX gsnodes_coarse ON gsnodes (coarse_id);
CREATE INDEX gsnodes_landcover ON gsnodes (landcover);
CREATE INDEX gsnodes_grade_bin ON gsnodes (grade_bin);
CREATE INDEX memberships_hyperedge ON memberships (hyperedge_id);

-- Named view of the GSNodes with their class name, for people reading the store.
CREATE VIEW gsnodes_named AS
SELECT n.*, c.name AS landcover_name
FROM gsnodes n JOIN landcover_classes c USING (landcover);
