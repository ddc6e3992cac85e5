/* The CPU check of an x86-64 build: runs before Rust's runtime (an ELF constructor),
 * compiled for the x86-64 baseline whatever the crate's target-cpu, so a binary built
 * for x86-64-v3 refuses an older CPU with a message instead of dying on an illegal
 * instruction. build.rs passes the features the build assumes as CAMAL_NEEDED, a
 * comma-separated list in rustc's names (CARGO_CFG_TARGET_FEATURE). */

#include <cpuid.h>
#include <stdint.h>
#include <string.h>
#include <unistd.h>

#ifndef CAMAL_NEEDED
#define CAMAL_NEEDED ""
#endif
#ifndef CAMAL_LEVEL
#define CAMAL_LEVEL "this build"
#endif

enum reg { EAX, EBX, ECX, EDX };

struct feature {
    const char *name; /* rustc's name */
    unsigned leaf, sub;
    enum reg reg;
    unsigned bit;
    int ymm; /* needs the OS to save AVX state (1), AVX-512 state (2) */
};

static const struct feature features[] = {
    {"sse3", 1, 0, ECX, 0, 0},        {"ssse3", 1, 0, ECX, 9, 0},
    {"fma", 1, 0, ECX, 12, 1},        {"cmpxchg16b", 1, 0, ECX, 13, 0},
    {"sse4.1", 1, 0, ECX, 19, 0},     {"sse4.2", 1, 0, ECX, 20, 0},
    {"movbe", 1, 0, ECX, 22, 0},      {"popcnt", 1, 0, ECX, 23, 0},
    {"xsave", 1, 0, ECX, 26, 0},      {"avx", 1, 0, ECX, 28, 1},
    {"f16c", 1, 0, ECX, 29, 1},       {"bmi1", 7, 0, EBX, 3, 0},
    {"avx2", 7, 0, EBX, 5, 1},        {"bmi2", 7, 0, EBX, 8, 0},
    {"avx512f", 7, 0, EBX, 16, 2},    {"avx512dq", 7, 0, EBX, 17, 2},
    {"avx512cd", 7, 0, EBX, 28, 2},   {"avx512bw", 7, 0, EBX, 30, 2},
    {"avx512vl", 7, 0, EBX, 31, 2},   {"lzcnt", 0x80000001u, 0, ECX, 5, 0},
};

static int checked;

static int os_saves(int ymm) {
    unsigned a, b, c, d;
    if (!__get_cpuid(1, &a, &b, &c, &d) || !(c & (1u << 27))) /* OSXSAVE */
        return 0;
    uint32_t lo, hi;
    __asm__ volatile("xgetbv" : "=a"(lo), "=d"(hi) : "c"(0));
    uint32_t want = ymm == 2 ? 0xe6u : 0x6u; /* SSE + AVX (+ opmask, ZMM) state */
    return (lo & want) == want;
}

static int has(const struct feature *f) {
    unsigned r[4] = {0, 0, 0, 0};
    if (!__get_cpuid_count(f->leaf, f->sub, &r[0], &r[1], &r[2], &r[3]))
        return 0;
    if (!(r[f->reg] & (1u << f->bit)))
        return 0;
    return f->ymm == 0 || os_saves(f->ymm);
}

static void say(const char *s) {
    ssize_t n = write(2, s, strlen(s));
    (void)n;
}

__attribute__((constructor)) static void camal_cpu_check(void) {
    char missing[256] = "";
    const char *list = CAMAL_NEEDED;
    for (size_t i = 0; i < sizeof features / sizeof features[0]; i++) {
        const char *name = features[i].name;
        size_t len = strlen(name);
        /* Is `name` an item of the comma-separated list? */
        const char *p = list;
        int needed = 0;
        while ((p = strstr(p, name)) != NULL) {
            if ((p == list || p[-1] == ',') && (p[len] == ',' || p[len] == '\0')) {
                needed = 1;
                break;
            }
            p += len;
        }
        if (needed && !has(&features[i]) && strlen(missing) + len + 3 < sizeof missing) {
            if (missing[0])
                strcat(missing, ", ");
            strcat(missing, name);
        }
    }
    checked = 1;
    if (missing[0]) {
        say("error: this camal was built for " CAMAL_LEVEL " CPUs, and this CPU lacks ");
        say(missing);
        say(".\nRebuild it for this machine: remove .cargo/config.toml (its target-cpu) and run "
            "`cargo build --release` (see the README, \"Building and platform notes\").\n");
        _exit(1);
    }
}

/* Referenced from Rust, so the linker keeps this object (and its constructor). */
int camal_cpu_checked(void) { return checked; }
