# @package data
# experiment=smoke with data=synthetic: a small simulated mill. A mill's own log
# (data=historian) keeps its size, so this applies to the simulator only.
num_coils: 20
coil_length: 200
