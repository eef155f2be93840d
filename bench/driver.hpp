// bench/driver.hpp -- what the C++ timing drivers under bench/ share: the median and the
// q-quantile of a set of timings, and pinning the calling thread to one CPU (Linux).
#pragma once

#include <pthread.h>
#include <sched.h>

#include <algorithm>
#include <cstddef>
#include <cstdio>
#include <vector>

/// The q-quantile (0 <= q <= 1, lower neighbour) of v; 0 for an empty v.
static inline double pct(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[static_cast<std::size_t>(q * (v.size() - 1))];
}

/// The median (upper middle for an even count) of v; 0 for an empty v.
static inline double median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

/// Pins the calling thread to CPU `cpu`; says so on stderr when it cannot.
static inline void pin_self(int cpu) {
  cpu_set_t set;
  CPU_ZERO(&set);
  CPU_SET(cpu, &set);
  if (pthread_setaffinity_np(pthread_self(), sizeof(set), &set) != 0) std::fprintf(stderr, "cannot pin to %d\n", cpu);
}
