_target_: sn.data.classification.ClassificationDataModule
# Real CGAL meshes (Debian's libcgal-demo), a class each. Each is deformed into subjects (smooth
# non-isometric changes of shape), each subject ARAP-posed, and every pose remeshed on its own,
# as the correspondence data's shapes are (the same generator and cache). Not cow: at the quick
# preset's source edge, each of its sound subjects took 32-59 draws (the others: 1-3).
shapes: [man, armadillo, homer, camel, elephant, bear, bull, dino, triceratops, bunny00, elk, hand]
subjects: 10               # per class
poses: 10                  # per subject
# The split. subjects: the last test_subjects subjects of every class are test (bodies never seen
# in training); poses: the last test_poses poses of every subject.
holdout: subjects
test_subjects: 2
test_poses: 2
vertices: 2000             # each shape is remeshed to about this many
subject: {}                # overrides of sn.geometry.subjects.SubjectParams
pose: {}                   # overrides of sn.geometry.correspondence.PoseParams
augment:
  rotation: none           # none, vertical (about up_axis) or so3: each training shape anew at every draw
up_axis: y
source_folder: null        # a folder of OBJ/PLY/OFF/STL meshes instead of the CGAL archive (names by stem)
source_edge_length: 0.01   # sources are remeshed evenly to this edge (unit diagonal) before deforming
val_fraction: 0.1          # of the training shapes
batch_size: 8
num_workers: 0
generation_workers: null   # null: all cores
cache_dir: null            # null: $XDG_CACHE_HOME/sn, else ~/.cache/sn
seed: 0                    # the dataset is fixed: the run's `seed` varies training only
verify_cache: true
