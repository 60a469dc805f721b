"""Camera motion before locations (seed section 4 and 2.1; Table 1, steps 4 to 8): robust
rotations by the iterative EVM, pairwise lines by S-REAPER, parallel rigidity. Imports numpy,
scipy and clarabel only."""
