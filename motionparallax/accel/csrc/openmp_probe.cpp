// Whether the C++ compiler builds with OpenMP (motionparallax.accel.operators._openmp_flags compiles this once).
#include <omp.h>

extern "C" int mp_openmp_probe() { return omp_get_max_threads(); }
