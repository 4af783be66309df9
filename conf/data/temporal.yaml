_target_: sn.data.temporal.TemporalDataModule
# Real meshes from Debian's libcgal-demo (closed, manifold, organic). Train and test
# are disjoint source meshes, as the paper split FAUST by subject.
train_sources: [man, armadillo, camel, bear, bunny00, refined_elephant, triceratops]
test_sources: [homer, bull, dino]
# A folder of OBJ/PLY/OFF/STL meshes (e.g. MPI-FAUST registrations) to use instead of
# the CGAL archive; the source lists then name files by stem. (+data.cgal_archive=PATH
# reads the archive from elsewhere.)
source_folder: null
source_edge_length: 0.01   # sources are remeshed evenly to this edge (unit diagonal): 5-11k vertices,
                           # near FAUST's 6,890; null keeps each mesh's own sampling
train_sequences: 8000      # paper: 10k sequences, 80/20 by subject
test_sequences: 2000
val_fraction: 0.05
window_offsets: 1          # windows start at frames 0 .. window_offsets-1: every start in training, start
                           # k mod window_offsets for validation and test window k. The authors' code uses 8
                           # (a random start in [0, 8) per draw); 1 starts every window at the release
patch: {}                  # overrides of sn.geometry.patches.PatchParams (15-ring patches of ~500
                           # vertices), e.g. +data.patch.rings=12
simulation:                # overrides of sn.geometry.simulate.FallParams (+data.simulation.friction=0.2)
  ym: 1.0                  # the stiffness: libigl's own default, as Sec. 6.2 names libigl's ARAP and no value.
                           # On softer patches (0.01, the default until 2026-12-25, FallParams' own) PointCloud
                           # no longer beat MLP (docs/results/temporal-diagnosis.md, issue 47 §3)
condition_frames: ${task.condition_frames}
predict_frames: ${task.predict_frames}
batch_size: 32
num_workers: 2
generation_workers: null   # null: all cores
cache_dir: null            # null: $XDG_CACHE_HOME/sn, else ~/.cache/sn (one cache for every folder you run from)
seed: 0                    # the dataset is a fixed benchmark: the run's `seed` varies training
                           # only, so seeds compare on one test set; data.seed draws another dataset
verify_cache: true
