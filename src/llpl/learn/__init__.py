"""Learning: imitation (eq. 8), A-GEM (eq. 9-11), knowledge evaluation (eq. 12-20), the lifelong loop
(Algorithm 1), the knowledge store and the update gate. Import the submodules directly."""
