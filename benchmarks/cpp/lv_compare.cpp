// A C++ loop of OpenRatSLAM's LocalViewMatch::compare (-O2): the speed reference of
// benchmarks/bench_ratslam.py's novel-frame rows. Written for this project (not OpenRatSLAM's source):
// the same algorithm on the same sizes. Every stored template (std::vector<double>, with its mean) that
// passes the mean pre-filter |mean - current mean| <= threshold + 0.005 is compared at every offset by a
// plain nested loop of absolute differences in double, row by row, with OpenRatSLAM's fast break (stop a
// pair once its running sum exceeds the least sum so far); the least sum wins (strict <: lowest template,
// then lowest offset).
//
//   panoramic:      offsets 0, step, .. < X; current[y][c] against template[y][(c + o) mod X]
//   non-panoramic:  offsets 0, step, .. <= 2S; current[y][S + c] against template[y][o + c], c < X - 2S
//
// Build and run (bench_ratslam.py does both):  g++ -O2 -o lv_compare lv_compare.cpp && ./lv_compare FILE N
// FILE (little endian): "LVC1", int32 T, ty, tx, panoramic, shift, step, Q, float64 threshold, then the
// T templates and the Q current views, each ty * tx float64 in row-major order. Each view is compared N
// times; prints one line per view: "view <q> id <id> err <err> offset <o> ms <median> min <fastest>" (ms per
// compare).
#include <algorithm>
#include <cfloat>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <vector>

struct Template {
    std::vector<double> data;
    double mean;
};

struct Match {
    int id;
    int offset;
    double err;
};

struct Setup {
    int ty, tx, panoramic, shift, step;
    double threshold;
};

static double mean_of(const double* v, int n) {
    double s = 0.0;
    for (int i = 0; i < n; ++i) s += v[i];
    return s / n;
}

// Sum of |current - template| over one offset, stopping after the row where it exceeds `limit`.
static double panoramic_sum(const Setup& s, const double* cur, const double* tm, int o, double limit) {
    double sum = 0.0;
    for (int y = 0; y < s.ty; ++y) {
        const double* c = cur + y * s.tx;
        const double* t = tm + y * s.tx;
        for (int x = 0; x < s.tx - o; ++x) sum += std::fabs(c[x] - t[x + o]);
        for (int x = s.tx - o; x < s.tx; ++x) sum += std::fabs(c[x] - t[x + o - s.tx]);
        if (sum > limit) break;
    }
    return sum;
}

static double shifted_sum(const Setup& s, const double* cur, const double* tm, int o, double limit) {
    const int w = s.tx - 2 * s.shift;
    double sum = 0.0;
    for (int y = 0; y < s.ty; ++y) {
        const double* c = cur + y * s.tx + s.shift;
        const double* t = tm + y * s.tx + o;
        for (int x = 0; x < w; ++x) sum += std::fabs(c[x] - t[x]);
        if (sum > limit) break;
    }
    return sum;
}

static Match compare(const Setup& s, const std::vector<Template>& store, const double* cur, double cur_mean) {
    Match best{-1, 0, DBL_MAX};
    double least = DBL_MAX;
    const int n_off = s.panoramic ? s.tx : 2 * s.shift + 1;
    for (size_t id = 0; id < store.size(); ++id) {
        const Template& vt = store[id];
        if (std::fabs(cur_mean - vt.mean) > s.threshold + 0.005) continue;
        for (int o = 0; o < n_off; o += s.step) {
            const double sum = s.panoramic ? panoramic_sum(s, cur, vt.data.data(), o, least)
                                           : shifted_sum(s, cur, vt.data.data(), o, least);
            if (sum < least) {
                least = sum;
                best.id = static_cast<int>(id);
                best.offset = o;
            }
        }
    }
    if (best.id >= 0) {
        const int cells = s.panoramic ? s.ty * s.tx : s.ty * (s.tx - 2 * s.shift);
        best.err = least / cells;
    }
    return best;
}

int main(int argc, char** argv) {
    if (argc < 2) {
        std::fprintf(stderr, "usage: %s FILE [repeats]\n", argv[0]);
        return 2;
    }
    const int repeats = argc > 2 ? std::max(1, std::atoi(argv[2])) : 5;
    std::FILE* f = std::fopen(argv[1], "rb");
    if (!f) {
        std::fprintf(stderr, "lv_compare: cannot open %s\n", argv[1]);
        return 2;
    }
    char magic[4];
    int32_t head[7];
    Setup s{};
    bool ok = std::fread(magic, 1, 4, f) == 4 && std::memcmp(magic, "LVC1", 4) == 0 &&
              std::fread(head, sizeof(int32_t), 7, f) == 7 && std::fread(&s.threshold, sizeof(double), 1, f) == 1;
    const int T = head[0], Q = head[6];
    s.ty = head[1];
    s.tx = head[2];
    s.panoramic = head[3];
    s.shift = head[4];
    s.step = head[5];
    const size_t cells = static_cast<size_t>(s.ty) * s.tx;
    std::vector<Template> store(ok ? T : 0);
    for (int t = 0; ok && t < T; ++t) {
        store[t].data.resize(cells);
        ok = std::fread(store[t].data.data(), sizeof(double), cells, f) == cells;
        store[t].mean = mean_of(store[t].data.data(), static_cast<int>(cells));
    }
    std::vector<double> views(ok ? cells * Q : 0);
    ok = ok && std::fread(views.data(), sizeof(double), views.size(), f) == views.size();
    std::fclose(f);
    if (!ok || s.step < 1 || s.tx < 1 || s.ty < 1) {
        std::fprintf(stderr, "lv_compare: %s is not a valid LVC1 file\n", argv[1]);
        return 2;
    }
    for (int q = 0; q < Q; ++q) {
        const double* cur = views.data() + q * cells;
        const double cur_mean = mean_of(cur, static_cast<int>(cells));
        std::vector<double> ms;
        Match m{};
        for (int r = 0; r < repeats; ++r) {
            const auto t0 = std::chrono::steady_clock::now();
            m = compare(s, store, cur, cur_mean);
            const auto t1 = std::chrono::steady_clock::now();
            ms.push_back(std::chrono::duration<double, std::milli>(t1 - t0).count());
        }
        std::sort(ms.begin(), ms.end());
        std::printf("view %d id %d err %.17g offset %d ms %.6f min %.6f\n", q, m.id, m.err, m.offset,
                    ms[ms.size() / 2], ms[0]);
    }
    return 0;
}
