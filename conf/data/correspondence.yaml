_target_: sn.data.correspondence.CorrespondenceDataModule
# Default data: near-isometric ARAP poses of real CGAL meshes (Debian's libcgal-demo), each pose
# remeshed on its own so that no two shapes share connectivity. Pairs are within one shape.
shapes: [man, armadillo, homer, camel, elephant, bear]
poses: 10                  # per shape
test_poses: 2              # holdout=poses: the last poses of every shape are the test split
holdout: poses             # or shapes: every pose of test_shapes is test (do features carry across shapes?)
test_shapes: []
# MPI-FAUST instead: the folder holding training/registrations/tr_reg_000.ply ... tr_reg_099.ply.
# The first faust_train are for training (the paper: 80 / 20). With remesh false the
# registrations keep the template's connectivity and the ground truth is the identity.
faust: null
faust_train: 80
vertices: 2000             # remeshed shapes have about this many vertices (FAUST: 6,890 unremeshed)
remesh: true               # the paper remeshed FAUST, removing the common-connectivity bias
# A source vertex is labelled with the target vertex nearest to its true point, when that is
# within this many target mean edge lengths (the paper kept the 60-70 % of FAUST matches within
# a small distance; results.json records the fraction kept).
label_tolerance: 0.5
pose:                      # sn.geometry.correspondence.PoseParams
  handles: 6               # extremities by farthest-point sampling; the first stays fixed
  handle_fraction: 0.03    # of the vertices, nearest to each extremity, moved rigidly
  max_angle: 25.0          # degrees of each handle's rotation about the centroid
  iterations: 30           # ARAP local-global steps
source_folder: null        # a folder of your own meshes (named in `shapes`) instead of CGAL's
source_edge_length: 0.01   # the sources are normalised and remeshed at this edge length first
val_fraction: 0.05         # of the training pairs
batch_size: 4              # pairs
num_workers: 2
generation_workers: null   # null: all cores
cache_dir: null            # null: $XDG_CACHE_HOME/sn, else ~/.cache/sn (one cache for every folder you run from)
seed: 0                    # the dataset is a fixed benchmark: the run's `seed` varies training only
verify_cache: true
