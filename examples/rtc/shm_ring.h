/* shm_ring.h -- a ring of fixed-size float32 records in POSIX shared memory, the shape
 * real-time controllers pass detector frames and mirror commands in: one writer that
 * never waits, any number of readers that never block it. Header-only (static inline),
 * C11 (<stdatomic.h>) and POSIX (shm_open, mmap); used by rtc_loop.c and mirrored by
 * producer.py (RingLayout), which must change with it.
 *
 * Layout (byte offsets, host byte order; a ring of S slots of V values):
 *
 *   header, SHM_RING_HEADER_BYTES = 256 bytes
 *     0   uint64  magic          SHM_RING_MAGIC ("FWFSRING"), stored last when created:
 *                                a reader that sees it sees every other header field
 *     8   uint32  version        SHM_RING_VERSION (1)
 *     12  uint32  header_bytes   offset of slot 0 = 256
 *     16  uint32  slots          S >= 1
 *     20  uint32  values         V >= 1, values per slot
 *     24  uint32  element_size   bytes per value: 4 (IEEE-754 float32)
 *     28  uint32  slot_bytes     stride between slots: 64 + V * 4 rounded up to 64
 *     64  uint64  published      records published since creation (atomic; its own
 *                                64-byte cache line, as the writer stores it per record)
 *     128 uint32  stop           nonzero: the consumers are asked to stop (atomic)
 *   slot k at header_bytes + k * slot_bytes, k = 0 .. S-1
 *     0   uint64  seq            seqlock sequence: odd while the slot is being written
 *                                (atomic)
 *     8   uint64  id             the record's frame id (the producer's frame counter)
 *     16  uint64  timestamp_ns   CLOCK_MONOTONIC when the writer filled the slot [ns]
 *     24  int32   status         commands rings: the pipeline's status (FWFS_OK, ...);
 *                                frames rings: 0
 *     64  float32 data[V]
 *
 * Writing record n (0, 1, 2, ...), into slot n % S: seq += 1 (odd), a release fence, the
 * fields and the data, seq += 1 (even, release), then published = n + 1 (release). The
 * writer never waits: a reader too slow to keep up loses records, and sees it.
 *
 * Reading record n, once published > n (acquire): in slot n % S, record n is complete
 * when seq == 2 (n / S + 1) (the slot's (n / S + 1)-th write has ended). Load seq
 * (acquire), copy the fields and data out, an acquire fence, load seq again: the copy is
 * record n when both loads give 2 (n / S + 1). A larger or changed value means the
 * writer has since overwritten (or is overwriting) the slot: record n is lost, and the
 * reader retries with a newer record (rtc_loop.c takes the newest). The copy in between
 * reads memory the writer may be storing to; the two sequence loads and the fence make
 * such a torn copy detectable, which is the seqlock's contract.
 *
 * Processes: the header's atomics must be lock-free (checked below) so that they work
 * across address spaces. A writer in another language without atomics (producer.py)
 * keeps the order above with plain aligned 8-byte stores, which x86-64 makes visible in
 * program order (total store order); on weakly ordered CPUs it needs the fences.
 *
 * Lifetime: the creator makes the object (shm_open O_EXCL: an existing name is refused,
 * a stale ring of a crashed run must be removed first: rm /dev/shm/NAME), sizes it,
 * fills the header and stores the magic last; the creator removes the name at the end
 * (shm_unlink); mappings stay valid until unmapped.
 */
#ifndef FWFS_RT_EXAMPLE_SHM_RING_H
#define FWFS_RT_EXAMPLE_SHM_RING_H

#include <errno.h>
#include <fcntl.h>
#include <stdatomic.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

#if ATOMIC_LLONG_LOCK_FREE != 2 || ATOMIC_LONG_LOCK_FREE != 2 || ATOMIC_INT_LOCK_FREE != 2
#error "shm_ring.h needs lock-free 32- and 64-bit atomics to share them between processes"
#endif

#define SHM_RING_MAGIC UINT64_C(0x474E495253465746) /* "FWFSRING" in little-endian bytes */
#define SHM_RING_VERSION 1u
#define SHM_RING_HEADER_BYTES 256u
#define SHM_RING_SLOT_HEADER_BYTES 64u
#define SHM_RING_ELEMENT_SIZE 4u /* float32 */

typedef struct {
  _Atomic uint64_t magic;
  uint32_t version;
  uint32_t header_bytes;
  uint32_t slots;
  uint32_t values;
  uint32_t element_size;
  uint32_t slot_bytes;
  unsigned char pad0[32];
  _Atomic uint64_t published;
  unsigned char pad1[56];
  _Atomic uint32_t stop;
  unsigned char pad2[124];
} shm_ring_header;

typedef struct {
  _Atomic uint64_t seq;
  uint64_t id;
  uint64_t timestamp_ns;
  int32_t status;
  unsigned char pad[36];
} shm_ring_slot;

_Static_assert(sizeof(shm_ring_header) == SHM_RING_HEADER_BYTES, "header size");
_Static_assert(offsetof(shm_ring_header, published) == 64, "published offset");
_Static_assert(offsetof(shm_ring_header, stop) == 128, "stop offset");
_Static_assert(sizeof(shm_ring_slot) == SHM_RING_SLOT_HEADER_BYTES, "slot header size");
_Static_assert(offsetof(shm_ring_slot, status) == 24, "status offset");

/* A mapped ring. */
typedef struct {
  shm_ring_header* header;
  unsigned char* base; /* the mapping */
  size_t bytes;        /* its length */
  uint32_t slots, values, slot_bytes;
  int writable;
} shm_ring;

/* Stride between slots [bytes] for `values` float32 values. */
static inline uint64_t shm_ring_slot_bytes(uint32_t values) {
  const uint64_t b = SHM_RING_SLOT_HEADER_BYTES + (uint64_t)values * SHM_RING_ELEMENT_SIZE;
  return (b + 63u) / 64u * 64u;
}

static inline shm_ring_slot* shm_ring_slot_at(const shm_ring* r, uint64_t n) {
  return (shm_ring_slot*)(r->base + SHM_RING_HEADER_BYTES + (size_t)(n % r->slots) * r->slot_bytes);
}

static inline float* shm_ring_data(shm_ring_slot* s) {
  return (float*)((unsigned char*)s + SHM_RING_SLOT_HEADER_BYTES);
}

static inline uint64_t shm_ring_now_ns(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (uint64_t)ts.tv_sec * UINT64_C(1000000000) + (uint64_t)ts.tv_nsec;
}

/* Creates ring `name` ("/name") with `slots` slots of `values` float32 values, every
 * page touched, the magic stored last. 0, or -1 with a message in err. */
static inline int shm_ring_create(shm_ring* r, const char* name, uint32_t slots, uint32_t values, char* err,
                                  size_t errlen) {
  memset(r, 0, sizeof *r);
  if (slots < 1 || values < 1) {
    snprintf(err, errlen, "%s: expected at least 1 slot of at least 1 value, got %u slots of %u", name, slots,
             values);
    return -1;
  }
  const uint64_t slot_bytes = shm_ring_slot_bytes(values);
  const uint64_t bytes = SHM_RING_HEADER_BYTES + slot_bytes * slots;
  if (slot_bytes > UINT32_MAX || bytes > (uint64_t)SIZE_MAX / 2) {
    snprintf(err, errlen, "%s: %u slots of %u values is too large", name, slots, values);
    return -1;
  }
  const int fd = shm_open(name, O_RDWR | O_CREAT | O_EXCL, 0600);
  if (fd < 0) {
    snprintf(err, errlen, "%s: shm_open: %s%s", name, strerror(errno),
             errno == EEXIST ? " (a ring of that name exists: remove /dev/shm/NAME if no process uses it)" : "");
    return -1;
  }
  if (ftruncate(fd, (off_t)bytes) != 0) {
    snprintf(err, errlen, "%s: ftruncate to %llu bytes: %s", name, (unsigned long long)bytes, strerror(errno));
    close(fd);
    shm_unlink(name);
    return -1;
  }
  void* m = mmap(NULL, (size_t)bytes, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
  close(fd);
  if (m == MAP_FAILED) {
    snprintf(err, errlen, "%s: mmap of %llu bytes: %s", name, (unsigned long long)bytes, strerror(errno));
    shm_unlink(name);
    return -1;
  }
  memset(m, 0, (size_t)bytes); /* fault every page in now, not on the loop */
  r->base = (unsigned char*)m;
  r->header = (shm_ring_header*)m;
  r->bytes = (size_t)bytes;
  r->slots = slots;
  r->values = values;
  r->slot_bytes = (uint32_t)slot_bytes;
  r->writable = 1;
  shm_ring_header* h = r->header;
  h->version = SHM_RING_VERSION;
  h->header_bytes = SHM_RING_HEADER_BYTES;
  h->slots = slots;
  h->values = values;
  h->element_size = SHM_RING_ELEMENT_SIZE;
  h->slot_bytes = (uint32_t)slot_bytes;
  atomic_store_explicit(&h->published, 0, memory_order_relaxed);
  atomic_store_explicit(&h->stop, 0, memory_order_relaxed);
  atomic_store_explicit(&h->magic, SHM_RING_MAGIC, memory_order_release);
  return 0;
}

/* Attaches existing ring `name` read-only and checks its header: the magic, the version,
 * float32 values, `values` per slot (0: any), and a size that holds every slot. 0, or -1
 * with a message in err naming the ring, the field and what was expected. */
static inline int shm_ring_attach(shm_ring* r, const char* name, uint32_t values, char* err, size_t errlen) {
  memset(r, 0, sizeof *r);
  const int fd = shm_open(name, O_RDONLY, 0);
  if (fd < 0) {
    snprintf(err, errlen, "%s: shm_open: %s (the producer creates this ring)", name, strerror(errno));
    return -1;
  }
  struct stat st;
  if (fstat(fd, &st) != 0 || st.st_size < (off_t)SHM_RING_HEADER_BYTES) {
    snprintf(err, errlen, "%s: expected at least the %u-byte header, the object has %lld bytes", name,
             SHM_RING_HEADER_BYTES, (long long)st.st_size);
    close(fd);
    return -1;
  }
  void* m = mmap(NULL, (size_t)st.st_size, PROT_READ, MAP_SHARED, fd, 0);
  close(fd);
  if (m == MAP_FAILED) {
    snprintf(err, errlen, "%s: mmap: %s", name, strerror(errno));
    return -1;
  }
  shm_ring_header* h = (shm_ring_header*)m;
  const char* bad = NULL;
  char expected[96] = "";
  if (atomic_load_explicit(&h->magic, memory_order_acquire) != SHM_RING_MAGIC) {
    bad = "magic";
    snprintf(expected, sizeof expected, "0x%016llx (\"FWFSRING\")", (unsigned long long)SHM_RING_MAGIC);
  } else if (h->version != SHM_RING_VERSION) {
    bad = "version";
    snprintf(expected, sizeof expected, "%u, got %u", SHM_RING_VERSION, h->version);
  } else if (h->header_bytes != SHM_RING_HEADER_BYTES) {
    bad = "header_bytes";
    snprintf(expected, sizeof expected, "%u, got %u", SHM_RING_HEADER_BYTES, h->header_bytes);
  } else if (h->element_size != SHM_RING_ELEMENT_SIZE) {
    bad = "element_size";
    snprintf(expected, sizeof expected, "4 (float32), got %u", h->element_size);
  } else if (h->slots < 1 || h->values < 1) {
    bad = "slots, values";
    snprintf(expected, sizeof expected, ">= 1 each, got %u and %u", h->slots, h->values);
  } else if (values && h->values != values) {
    bad = "values";
    snprintf(expected, sizeof expected, "%u (the pipeline's frame size N*N), got %u", values, h->values);
  } else if (h->slot_bytes != shm_ring_slot_bytes(h->values)) {
    bad = "slot_bytes";
    snprintf(expected, sizeof expected, "%llu, got %u", (unsigned long long)shm_ring_slot_bytes(h->values),
             h->slot_bytes);
  } else if ((uint64_t)st.st_size < SHM_RING_HEADER_BYTES + (uint64_t)h->slot_bytes * h->slots) {
    bad = "object size";
    snprintf(expected, sizeof expected, "at least %llu bytes for %u slots, got %lld",
             (unsigned long long)(SHM_RING_HEADER_BYTES + (uint64_t)h->slot_bytes * h->slots), h->slots,
             (long long)st.st_size);
  }
  if (bad) {
    snprintf(err, errlen, "%s: %s: expected %s", name, bad, expected);
    munmap(m, (size_t)st.st_size);
    return -1;
  }
  r->base = (unsigned char*)m;
  r->header = h;
  r->bytes = (size_t)st.st_size;
  r->slots = h->slots;
  r->values = h->values;
  r->slot_bytes = h->slot_bytes;
  r->writable = 0;
  return 0;
}

static inline void shm_ring_detach(shm_ring* r) {
  if (r->base) munmap(r->base, r->bytes);
  memset(r, 0, sizeof *r);
}

/* Records published so far (acquire: the records below it are visible). */
static inline uint64_t shm_ring_published(const shm_ring* r) {
  return atomic_load_explicit(&r->header->published, memory_order_acquire);
}

static inline int shm_ring_stopped(const shm_ring* r) {
  return atomic_load_explicit(&r->header->stop, memory_order_relaxed) != 0;
}

static inline void shm_ring_set_stop(shm_ring* r) {
  atomic_store_explicit(&r->header->stop, 1u, memory_order_release);
}

/* Publishes record `published` (the next one): values floats of `data`, its id and
 * status. The one writer of the ring calls it; it never waits or allocates. */
static inline void shm_ring_write(shm_ring* r, const float* data, uint64_t id, int32_t status) {
  const uint64_t n = atomic_load_explicit(&r->header->published, memory_order_relaxed);
  shm_ring_slot* s = shm_ring_slot_at(r, n);
  const uint64_t seq = atomic_load_explicit(&s->seq, memory_order_relaxed);
  atomic_store_explicit(&s->seq, seq + 1, memory_order_relaxed);
  atomic_thread_fence(memory_order_release); /* the odd seq is seen before any new data */
  s->id = id;
  s->timestamp_ns = shm_ring_now_ns();
  s->status = status;
  memcpy(shm_ring_data(s), data, sizeof(float) * r->values);
  atomic_store_explicit(&s->seq, seq + 2, memory_order_release);
  atomic_store_explicit(&r->header->published, n + 1, memory_order_release);
}

/* Copies record n (published > n) into data (values floats) with its id, timestamp and
 * status (each pointer may be NULL). 0 when the copy is record n, whole; -1 when the
 * writer overwrote the slot (record n is lost: retry with a newer one). Never waits. */
static inline int shm_ring_read(const shm_ring* r, uint64_t n, float* data, uint64_t* id, uint64_t* timestamp_ns,
                                int32_t* status) {
  shm_ring_slot* s = shm_ring_slot_at(r, n);
  const uint64_t want = 2 * (n / r->slots + 1);
  if (atomic_load_explicit(&s->seq, memory_order_acquire) != want) return -1;
  const uint64_t i = s->id, t = s->timestamp_ns;
  const int32_t st = s->status;
  memcpy(data, shm_ring_data(s), sizeof(float) * r->values);
  atomic_thread_fence(memory_order_acquire); /* the copy above completes before the check */
  if (atomic_load_explicit(&s->seq, memory_order_relaxed) != want) return -1;
  if (id) *id = i;
  if (timestamp_ns) *timestamp_ns = t;
  if (status) *status = st;
  return 0;
}

#endif /* FWFS_RT_EXAMPLE_SHM_RING_H */
