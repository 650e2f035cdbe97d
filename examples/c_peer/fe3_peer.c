/*
 * fe3_peer.c - a simulator written in C that speaks the fe3lite process-separated protocol,
 * version 1 (docs/protocol.md), on the CPU path (POSIX shared memory), and flies the model of
 * docs/spec.md.
 *
 * It shows that the protocol is language-neutral (written from docs/protocol.md, it takes the
 * simulator's side and is driven by the Python agent, fe3lite.ipc.RemoteSim), and it is an
 * independent implementation of the model, written from docs/spec.md, not from the Taichi
 * kernels: double precision instead of float32, headings as angles instead of unit vectors,
 * its own power model. tests/test_ipc_cpeer.py flies the same scenarios and actions through
 * it and through fe3lite.Simulator and compares the trajectories and the outcomes.
 *
 *   build:  cc -std=c11 -O2 -Wall -Wextra -o fe3_peer fe3_peer.c -lrt -lm
 *   run:    ./fe3_peer FIFO_DIR          (then: RemoteSim(B, config, fifo_dir=FIFO_DIR))
 *
 * What it models (docs/spec.md sections): kinematics at decision steps and substeps with the
 * heading-rate limit and the wind crab (2); arrival, NMAC at every substep, state-based
 * detection, connection, resolution, truncation and fly-out (3); the Table-2 observation with
 * mirroring (4.1-4.3); the reward of Table 3 with the energy-to-go term of docs/rewards.md (4.4); the power in level flight (6). The numbers
 * of the configuration (time steps, rate limit, thresholds, look-ahead, limits, power and
 * reward parameters) come from the `config` line of HELLO; a configuration it does not model
 * (`include_turn_load`, `drag_mode="projected"`) is refused by name. It keeps its own double-
 * precision state per row and writes the float32 buffers after every request; of the agent's
 * edits it reads back only the phase of each row (e.g. EMPTY), not the state. Limits: 91
 * actions (max_offset_deg 45, offset_step_deg 1), level flight, and RESET validation checks
 * that the scenario values are finite, not their ranges.
 *
 * Faults: the agent dying is noticed within 50 ms (pipe hang-up, or its pid gone); the
 * segment, the FIFOs and server.info are removed on every exit path (atexit, SIGTERM/SIGINT/
 * SIGHUP); a stale directory left by a crashed run is recovered at start-up.
 */
#define _POSIX_C_SOURCE 200809L
#define _DEFAULT_SOURCE
#define _XOPEN_SOURCE 700
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <signal.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <sys/types.h>
#include <time.h>
#include <unistd.h>

#define PROTOCOL_VERSION 1
#define MAGIC 0x50334546u /* 'F' 'E' '3' 'P' */
#define HEADER_SIZE 20
#define MAX_BODY (1u << 20)
#define POLL_SLICE_MS 50

enum { HELLO = 1, WELCOME = 2, REFUSE = 3, RESET = 4, STEP = 5, FLYOUT = 6, PING = 7, SHUTDOWN = 8,
       DONE = 9, ERROR = 10 };
enum { FLAG_VALIDATE = 1 };
enum { PHASE_APPROACH = 1, PHASE_CONNECTED = 2, PHASE_ENDED = 3, PHASE_FLYOUT = 4, PHASE_FLYOUT_DONE = 5,
       PHASE_NO_CONFLICT = 6 };
enum { EXIT_OK = 0, EXIT_STARTUP = 2, EXIT_PEER = 3, EXIT_HANDSHAKE = 4 };

/* ------------------------------------------------------------------ files, cleanup --- */
static char g_dir[3072], g_to_sim[4096], g_to_agent[4096], g_info[4096], g_info_tmp[4096];
static char g_shm_name[64];
static volatile sig_atomic_t g_listening = 0;
static int g_rfd = -1, g_wfd = -1;
static pid_t g_client_pid = 0;

static void cleanup(void) {
    /* only async-signal-safe calls: also run from the signal handler */
    if (g_shm_name[0]) { shm_unlink(g_shm_name); g_shm_name[0] = 0; }
    if (g_listening) {
        unlink(g_to_sim); unlink(g_to_agent); unlink(g_info); unlink(g_info_tmp);
        g_listening = 0;
    }
}

static void on_signal(int sig) {
    cleanup();
    _exit(128 + sig);
}

static void vlogmsg(const char *fmt, va_list ap) {
    fprintf(stderr, "fe3_peer[%d]: ", (int)getpid());
    vfprintf(stderr, fmt, ap);
    fputc('\n', stderr);
}

static void logmsg(const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlogmsg(fmt, ap);
    va_end(ap);
}

static void die(int code, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlogmsg(fmt, ap);
    va_end(ap);
    exit(code); /* atexit(cleanup) runs */
}

static int pid_alive(pid_t pid) {
    if (pid <= 0) return 1; /* unknown: only the pipe tells */
    if (kill(pid, 0) != 0 && errno == ESRCH) return 0;
    char path[64], buf[512];
    snprintf(path, sizeof path, "/proc/%d/stat", (int)pid);
    FILE *f = fopen(path, "r");
    if (!f) return 1;
    size_t n = fread(buf, 1, sizeof buf - 1, f);
    fclose(f);
    buf[n] = 0;
    char *p = strrchr(buf, ')');
    return !(p && p[1] == ' ' && p[2] == 'Z');
}

static void write_info(void) {
    FILE *f = fopen(g_info_tmp, "w");
    if (!f) die(EXIT_STARTUP, "cannot write %s: %s", g_info_tmp, strerror(errno));
    fprintf(f, "pid %d\nprotocol %d\ndevice cpu\n", (int)getpid(), PROTOCOL_VERSION);
    if (g_shm_name[0]) fprintf(f, "shm_name %s\n", g_shm_name);
    if (g_client_pid) fprintf(f, "client_pid %d\n", (int)g_client_pid);
    fclose(f);
    if (rename(g_info_tmp, g_info) != 0) die(EXIT_STARTUP, "cannot rename %s: %s", g_info_tmp, strerror(errno));
}

/* A directory left by a crashed run: remove its files; refuse one a live simulator uses. */
static void recover_dir(void) {
    FILE *f = fopen(g_info, "r");
    if (f) {
        char line[512];
        int pid = 0;
        char shm[256] = "";
        while (fgets(line, sizeof line, f)) {
            if (sscanf(line, "pid %d", &pid) == 1) continue;
            if (sscanf(line, "shm_name %255s", shm) == 1) continue;
        }
        fclose(f);
        if (pid > 0 && pid != getpid() && pid_alive(pid))
            die(EXIT_STARTUP, "FIFO directory %s is in use by a running simulator (pid %d)", g_dir, pid);
        if (shm[0] && shm_unlink(shm) == 0) logmsg("recovered stale segment %s of dead pid %d", shm, pid);
        unlink(g_info);
        logmsg("recovered stale FIFO directory %s (pid %d is not running)", g_dir, pid);
    }
    struct stat st;
    if (lstat(g_to_sim, &st) == 0) {
        if (!S_ISFIFO(st.st_mode)) die(EXIT_STARTUP, "%s exists and is not a FIFO", g_to_sim);
        int fd = open(g_to_sim, O_WRONLY | O_NONBLOCK);
        if (fd >= 0) { close(fd); die(EXIT_STARTUP, "FIFO directory %s is in use (a reader has %s open)", g_dir, g_to_sim); }
    }
    unlink(g_to_sim); unlink(g_to_agent); unlink(g_info_tmp);
}

/* ------------------------------------------------------------------------ pipes --- */
/* Read exactly n bytes. Returns 0, or -1 when the writer closed (EOF) or the client died. */
static int read_exact(int fd, void *buf, size_t n) {
    size_t have = 0;
    struct pollfd p = {fd, POLLIN, 0};
    while (have < n) {
        int r = poll(&p, 1, POLL_SLICE_MS);
        if (r < 0 && errno == EINTR) continue;
        if (r > 0) {
            ssize_t k = read(fd, (char *)buf + have, n - have);
            if (k < 0 && (errno == EAGAIN || errno == EINTR)) continue;
            if (k <= 0) return -1;
            have += (size_t)k;
        } else if (!pid_alive(g_client_pid)) {
            return -1;
        }
    }
    return 0;
}

static void write_all(const void *buf, size_t n) {
    size_t done = 0;
    struct timespec t0;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    while (done < n) {
        ssize_t k = write(g_wfd, (const char *)buf + done, n - done);
        if (k > 0) { done += (size_t)k; continue; }
        if (k < 0 && errno == EPIPE) die(EXIT_PEER, "client pid %d is gone (its read pipe is closed)", (int)g_client_pid);
        if (k < 0 && errno != EAGAIN && errno != EINTR) die(EXIT_PEER, "write: %s", strerror(errno));
        struct timespec t;
        clock_gettime(CLOCK_MONOTONIC, &t);
        if (t.tv_sec - t0.tv_sec > 5) die(EXIT_PEER, "client pid %d has not read its pipe for 5 s", (int)g_client_pid);
        struct pollfd p = {g_wfd, POLLOUT, 0};
        poll(&p, 1, POLL_SLICE_MS);
    }
}

static void put_u32(unsigned char *p, uint32_t v) { memcpy(p, &v, 4); } /* little-endian host */
static void put_u16(unsigned char *p, uint16_t v) { memcpy(p, &v, 2); }
static uint32_t get_u32(const unsigned char *p) { uint32_t v; memcpy(&v, p, 4); return v; }
static uint16_t get_u16(const unsigned char *p) { uint16_t v; memcpy(&v, p, 2); return v; }

static void send_msg(uint16_t type, uint32_t seq, uint32_t arg, const char *body) {
    size_t len = body ? strlen(body) : 0;
    unsigned char *m = malloc(HEADER_SIZE + len);
    if (!m) die(EXIT_PEER, "out of memory");
    put_u32(m, MAGIC); put_u16(m + 4, PROTOCOL_VERSION); put_u16(m + 6, type);
    put_u32(m + 8, seq); put_u32(m + 12, arg); put_u32(m + 16, (uint32_t)len);
    if (len) memcpy(m + HEADER_SIZE, body, len);
    write_all(m, HEADER_SIZE + len);
    free(m);
}

typedef struct { uint16_t version, type; uint32_t seq, arg, len; char *body; } msg_t;

/* Returns 0, or -1 on EOF / dead client. */
static int recv_msg(msg_t *m) {
    unsigned char h[HEADER_SIZE];
    if (read_exact(g_rfd, h, HEADER_SIZE) != 0) return -1;
    if (get_u32(h) != MAGIC) die(EXIT_PEER, "bad magic 0x%08x: the client does not speak this protocol", get_u32(h));
    m->version = get_u16(h + 4); m->type = get_u16(h + 6);
    m->seq = get_u32(h + 8); m->arg = get_u32(h + 12); m->len = get_u32(h + 16);
    if (m->len > MAX_BODY) die(EXIT_PEER, "body_len %u exceeds %u", m->len, MAX_BODY);
    m->body = calloc(m->len + 1, 1);
    if (!m->body) die(EXIT_PEER, "out of memory");
    if (m->len && read_exact(g_rfd, m->body, m->len) != 0) { free(m->body); return -1; }
    return 0;
}

static void open_to_agent(void) {
    for (int tries = 0; tries < 1000 && g_wfd < 0; tries++) { /* up to 5 s */
        g_wfd = open(g_to_agent, O_WRONLY | O_NONBLOCK);
        if (g_wfd < 0 && errno != ENXIO) die(EXIT_PEER, "open %s: %s", g_to_agent, strerror(errno));
        if (g_wfd < 0) usleep(5000);
    }
    if (g_wfd < 0) die(EXIT_PEER, "the client did not open %s for reading", g_to_agent);
}

static void refuse(uint32_t seq, const char *fmt, ...) {
    char reason[1024];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(reason, sizeof reason, fmt, ap);
    va_end(ap);
    if (g_wfd < 0) open_to_agent();
    send_msg(REFUSE, seq, 0, reason);
    die(EXIT_HANDSHAKE, "handshake refused: %s", reason);
}

/* --------------------------------------------------------------------- layout --- */
typedef struct { char name[32], dtype[16]; unsigned long long offset, nbytes; unsigned long d0, d1; int ndim; } buf_t;
#define MAX_BUFS 32
#define MAX_COLS 512
static buf_t g_bufs[MAX_BUFS];
static int g_nbufs;
static struct { char buffer[32]; int index; char name[64]; } g_cols[MAX_COLS];
static int g_ncols;

static buf_t *find_buf(const char *name) {
    for (int i = 0; i < g_nbufs; i++) if (!strcmp(g_bufs[i].name, name)) return &g_bufs[i];
    return NULL;
}

static int col_count(const char *buffer) {
    int n = 0;
    for (int i = 0; i < g_ncols; i++) if (!strcmp(g_cols[i].buffer, buffer)) n++;
    return n;
}

static const char *col_name(const char *buffer, int index) {
    for (int i = 0; i < g_ncols; i++)
        if (!strcmp(g_cols[i].buffer, buffer) && g_cols[i].index == index) return g_cols[i].name;
    return NULL;
}

/* Index of a named column, or refuse the handshake naming it. */
static int need_col(uint32_t seq, const char *buffer, const char *name) {
    for (int i = 0; i < g_ncols; i++)
        if (!strcmp(g_cols[i].buffer, buffer) && !strcmp(g_cols[i].name, name)) return g_cols[i].index;
    refuse(seq, "layout mismatch: column %s '%s' is missing; the C peer needs it", buffer, name);
    return -1;
}

static buf_t *need_buf(uint32_t seq, const char *name, const char *dtype, int ndim, unsigned long d0,
                       unsigned long long total) {
    buf_t *b = find_buf(name);
    if (!b) refuse(seq, "layout mismatch: buffer '%s' is missing; the C peer needs it", name);
    if (strcmp(b->dtype, dtype)) refuse(seq, "layout mismatch: buffer %s: dtype %s, the C peer needs %s", name, b->dtype, dtype);
    if (b->ndim != ndim) refuse(seq, "layout mismatch: buffer %s: %d dimensions, the C peer needs %d", name, b->ndim, ndim);
    if (d0 && b->d0 != d0) refuse(seq, "layout mismatch: buffer %s: %lu rows, batch_size is %lu", name, b->d0, d0);
    unsigned long long size = strcmp(dtype, "uint8") == 0 ? 1 : (strcmp(dtype, "int64") == 0 ? 8 : 4);
    unsigned long long want = (unsigned long long)b->d0 * (ndim == 2 ? b->d1 : 1) * size;
    if (b->nbytes != want) refuse(seq, "layout mismatch: buffer %s: nbytes %llu, its shape needs %llu", name, b->nbytes, want);
    if (b->offset % 8 || b->offset + b->nbytes > total)
        refuse(seq, "layout mismatch: buffer %s: offset %llu is misaligned or past total_bytes %llu", name, b->offset, total);
    return b;
}

/* ------------------------------------------------------------------ the model --- */
/* docs/spec.md, default SimConfig: written from the spec, in double precision, with headings
 * as angles (rad, clockwise from north) where the Taichi kernels use float32 unit vectors. */
#define DEG (M_PI / 180.0)
/* The SimConfig fields the model reads, with their defaults; the `config` line of HELLO sets
 * them (parse_config). Names as in fe3lite.config, nested ones as in its JSON. */
static struct {
    double decision_dt_s, substep_dt_s, max_heading_rate_deg_s, nmac_radius_m, nmac_height_m, broadcast_range_m,
        lookahead_s, resolution_margin, agent_time_limit_s, sim_time_limit_s;
    double mass_kg, n_rotors, rotor_diameter_m, front_plate_area_m2, air_density_kg_m3, gravity_m_s2, kappa,
        profile_mu_factor, solidity, blade_cd0, tip_speed_m_s, electrical_efficiency;
    double w_energy, w_progress, terminal_base, w_late, late_threshold_s, w_extra_energy, w_nmac, energy_unit_j,
        distance_unit_m, w_energy_to_go;
    int include_profile;
} g_cfg = {1.0, 0.1, 150.0, 152.4, 30.48, 6000.0, 180.0, 0.0, 300.0, 4100.0,
           1.41, 4, 0.24, 0.012, 1.225, 9.81, 1.15, 4.65, 0.10, 0.012, 72.0, 1.0,
           -0.002, 0.001, 0.75, -0.5, 60.0, -0.001, 0.0, 1000.0, 1.0, 0.0, 1};
static int g_n_substeps = 10;
#define SUBSTEP_S g_cfg.substep_dt_s
#define N_SUBSTEPS g_n_substeps
#define DECISION_S g_cfg.decision_dt_s
#define MAX_TURN_RAD (g_cfg.max_heading_rate_deg_s * DEG * SUBSTEP_S) /* the rate limit over one substep */
#define NMAC_R_M g_cfg.nmac_radius_m
#define NMAC_H_M g_cfg.nmac_height_m
#define RESOLVE_R_M (g_cfg.nmac_radius_m * (1.0 + g_cfg.resolution_margin))
#define BROADCAST_M g_cfg.broadcast_range_m
#define LOOKAHEAD_S g_cfg.lookahead_s
#define AGENT_LIMIT_S g_cfg.agent_time_limit_s
#define SIM_LIMIT_S g_cfg.sim_time_limit_s
#define TIME_SLACK_S 1e-3
#define EPS_V2 1e-6
#define EPS_DIST_M 1e-6
#define N_ACTIONS 91
#define CENTER_ACTION 45

/* Read the numbers of the HELLO `config` JSON (flat "key":value search: the keys are unique).
 * Returns NULL, or what the model cannot do, for the REFUSE message. */
static const char *parse_config(const char *json, char *why, size_t n) {
    static const struct { const char *key; double *field; } nums[] = {
        {"decision_dt_s", &g_cfg.decision_dt_s}, {"substep_dt_s", &g_cfg.substep_dt_s},
        {"max_heading_rate_deg_s", &g_cfg.max_heading_rate_deg_s}, {"nmac_radius_m", &g_cfg.nmac_radius_m},
        {"nmac_height_m", &g_cfg.nmac_height_m}, {"broadcast_range_m", &g_cfg.broadcast_range_m},
        {"lookahead_s", &g_cfg.lookahead_s}, {"resolution_margin", &g_cfg.resolution_margin},
        {"agent_time_limit_s", &g_cfg.agent_time_limit_s}, {"sim_time_limit_s", &g_cfg.sim_time_limit_s},
        {"mass_kg", &g_cfg.mass_kg}, {"n_rotors", &g_cfg.n_rotors}, {"rotor_diameter_m", &g_cfg.rotor_diameter_m},
        {"front_plate_area_m2", &g_cfg.front_plate_area_m2}, {"air_density_kg_m3", &g_cfg.air_density_kg_m3},
        {"gravity_m_s2", &g_cfg.gravity_m_s2}, {"kappa", &g_cfg.kappa}, {"profile_mu_factor", &g_cfg.profile_mu_factor},
        {"solidity", &g_cfg.solidity}, {"blade_cd0", &g_cfg.blade_cd0}, {"tip_speed_m_s", &g_cfg.tip_speed_m_s},
        {"electrical_efficiency", &g_cfg.electrical_efficiency},
        {"w_energy", &g_cfg.w_energy}, {"w_progress", &g_cfg.w_progress}, {"terminal_base", &g_cfg.terminal_base},
        {"w_late", &g_cfg.w_late}, {"late_threshold_s", &g_cfg.late_threshold_s},
        {"w_extra_energy", &g_cfg.w_extra_energy}, {"w_nmac", &g_cfg.w_nmac}, {"energy_unit_j", &g_cfg.energy_unit_j},
        {"distance_unit_m", &g_cfg.distance_unit_m}, {"w_energy_to_go", &g_cfg.w_energy_to_go}};
    static const char *unsupported[] = {"\"include_turn_load\":true", "\"drag_mode\":\"projected\""};
    char pat[64];
    for (size_t k = 0; k < sizeof nums / sizeof nums[0]; k++) {
        snprintf(pat, sizeof pat, "\"%s\":", nums[k].key);
        const char *at = strstr(json, pat);
        char *end = NULL;
        double v = at ? strtod(at + strlen(pat), &end) : NAN;
        if (!at || end == at + strlen(pat) || !isfinite(v)) {
            snprintf(why, n, "config: field %s is missing or not a number", nums[k].key);
            return why;
        }
        *nums[k].field = v;
    }
    for (size_t k = 0; k < sizeof unsupported / sizeof unsupported[0]; k++)
        if (strstr(json, unsupported[k])) {
            snprintf(why, n, "config: %s is not modelled by the C peer", unsupported[k]);
            return why;
        }
    g_cfg.include_profile = strstr(json, "\"include_profile\":false") == NULL;
    g_n_substeps = (int)lround(g_cfg.decision_dt_s / g_cfg.substep_dt_s);
    return NULL;
}

/* Power required in level flight at horizontal airspeed vh (docs/spec.md 6.2, Phantom 4 of 6.3). */
static double power_level_w(double vh) {
    const double m = g_cfg.mass_kg, g = g_cfg.gravity_m_s2, rho = g_cfg.air_density_kg_m3;
    const double fx = g_cfg.front_plate_area_m2, radius = g_cfg.rotor_diameter_m / 2, n_rot = g_cfg.n_rotors;
    const double kappa = g_cfg.kappa, k_mu = g_cfg.profile_mu_factor, sigma = g_cfg.solidity, cd0 = g_cfg.blade_cd0;
    const double tip = g_cfg.tip_speed_m_s;
    double weight = m * g, drag = 0.5 * rho * fx * vh * vh;
    double thrust = hypot(drag, weight), tilt = atan2(drag, weight);
    double vn = fmax(vh * sin(tilt), 0.0), vt = vh * cos(tilt);
    double area = n_rot * M_PI * radius * radius;
    double v_hover = sqrt(thrust / (2.0 * rho * area)), vi = v_hover;
    for (int k = 0; k < 6; k++) {
        double a = vn + vi, q = a * a + vt * vt;
        double f = vi * vi * q - pow(v_hover, 4), fp = 2.0 * vi * q + 2.0 * vi * vi * a;
        vi = fmax(vi - f / fp, 1e-4);
    }
    double mu = vt / tip;
    double profile = g_cfg.include_profile * n_rot * sigma * cd0 / 8.0 * rho * M_PI * radius * radius * pow(tip, 3)
                     * (1.0 + k_mu * mu * mu);
    return fmax(kappa * thrust * vi + drag * vh + profile, profile) / g_cfg.electrical_efficiency;
}

typedef struct {
    double ox, oy, opsi, oxd, oyd, va_o, alt_o;     /* ownship */
    double ix, iy, ipsi, ixd, iyd, va_i, alt_i;     /* intruder */
    double wx, wy, cpx, cpy, route_psi, mirror;
    double p_w, route_e, intr_leave_t;
    long n_sub;                                     /* time = n_sub * SUBSTEP_S */
    double energy, path, agent_t, offset_deg, arrival_t;
    double range, tcpa, dcpa, tin, tout, tc;
    double connect_t, connect_tc, min_sep_conn, min_sep_after, end_t, end_tc;
    double step_e, step_prog, extra_e, reward;
    int phase, term, trunc, resolved, nmac, own_arr, intr_arr, steps, last_action, los_after, nmac_after;
    int decisions_total;
} row_t;

static double course_of(double dx, double dy) { return atan2(dx, dy); }
static double wrap(double a) { while (a > M_PI) a -= 2 * M_PI; while (a <= -M_PI) a += 2 * M_PI; return a; }
static double now_s(const row_t *r) { return (double)r->n_sub * SUBSTEP_S; }
static int vertical_overlap(const row_t *r) { return fabs(r->alt_i - r->alt_o) < NMAC_H_M; }

/* heading whose air velocity plus the wind tracks the course chi (docs/spec.md 2, wind crab) */
static double crab(double chi, double va, double wx, double wy) {
    double nx = cos(chi), ny = -sin(chi); /* unit vector to the right of the course */
    double s = fmax(-1.0, fmin(1.0, -(wx * nx + wy * ny) / va));
    return chi + asin(s);
}

static void own_velocity(const row_t *r, double *vx, double *vy) {
    *vx = r->own_arr ? 0.0 : r->va_o * sin(r->opsi) + r->wx;
    *vy = r->own_arr ? 0.0 : r->va_o * cos(r->opsi) + r->wy;
}

static void intr_velocity(const row_t *r, double *vx, double *vy) {
    *vx = r->intr_arr ? 0.0 : r->va_i * sin(r->ipsi) + r->wx;
    *vy = r->intr_arr ? 0.0 : r->va_i * cos(r->ipsi) + r->wy;
}

/* The direct leg from here: ground velocity and time to the destination. */
static void direct_leg(const row_t *r, double *vx, double *vy, double *t) {
    double dx = r->oxd - r->ox, dy = r->oyd - r->oy, d = hypot(dx, dy);
    *vx = *vy = *t = 0.0;
    if (d > EPS_DIST_M) {
        double psi = crab(course_of(dx, dy), r->va_o, r->wx, r->wy);
        *vx = r->va_o * sin(psi) + r->wx;
        *vy = r->va_o * cos(psi) + r->wy;
        *t = d / ((*vx * dx + *vy * dy) / d);
    }
}

/* State-based detection (docs/spec.md 3). Returns 1 when a conflict is predicted. */
static int detect(row_t *r) {
    double ovx, ovy, ivx, ivy;
    own_velocity(r, &ovx, &ovy);
    intr_velocity(r, &ivx, &ivy);
    double rx = r->ix - r->ox, ry = r->iy - r->oy, vx = ivx - ovx, vy = ivy - ovy, vv = vx * vx + vy * vy;
    double tcpa = vv > EPS_V2 ? -(rx * vx + ry * vy) / vv : 0.0;
    double mx = rx + vx * tcpa, my = ry + vy * tcpa, d2 = mx * mx + my * my;
    double tin = INFINITY, tout = -INFINITY;
    if (d2 < NMAC_R_M * NMAC_R_M) {
        if (vv > EPS_V2) {
            double half = sqrt(NMAC_R_M * NMAC_R_M - d2) / sqrt(vv);
            tin = tcpa - half;
            tout = tcpa + half;
        } else {
            tin = -INFINITY;
            tout = INFINITY;
        }
    }
    if (!vertical_overlap(r)) { tin = INFINITY; tout = -INFINITY; } /* level flight: never overlaps */
    int conflict = rx * rx + ry * ry <= BROADCAST_M * BROADCAST_M && tin <= tout && tout > 0.0 && tin <= LOOKAHEAD_S;
    if (r->intr_arr) { conflict = 0; tin = INFINITY; tout = -INFINITY; }
    r->range = hypot(rx, ry);
    r->tcpa = tcpa;
    r->dcpa = sqrt(d2);
    r->tin = tin;
    r->tout = tout;
    r->tc = conflict ? fmax(tin, 0.0) : LOOKAHEAD_S;
    return conflict;
}

/* "Resolved": flying direct from here keeps the predicted distance >= R until the ownship
 * arrives or the intruder leaves (docs/spec.md 3). */
static int line_of_sight_clear(const row_t *r) {
    if (r->intr_arr || !vertical_overlap(r)) return 1;
    double gvx, gvy, t_own, ivx, ivy;
    direct_leg(r, &gvx, &gvy, &t_own);
    intr_velocity(r, &ivx, &ivy);
    double horizon = fmin(t_own, r->intr_leave_t - now_s(r));
    double rx = r->ix - r->ox, ry = r->iy - r->oy, vx = ivx - gvx, vy = ivy - gvy, vv = vx * vx + vy * vy;
    double ts = vv > EPS_V2 ? fmin(fmax(-(rx * vx + ry * vy) / vv, 0.0), horizon) : 0.0;
    double mx = rx + vx * ts, my = ry + vy * ts;
    return mx * mx + my * my >= RESOLVE_R_M * RESOLVE_R_M;
}

/* Move (x, y) by (dx, dy); flying direct, arrive when the destination is within this move, or
 * behind it once the heading has settled. Returns the fraction of the substep flown. */
static double move(double *x, double *y, double dx, double dy, double xd, double yd, int direct, int settled,
                   int *arrived) {
    double ex = xd - *x, ey = yd - *y, step2 = dx * dx + dy * dy;
    if (direct && (ex * ex + ey * ey <= step2 || (settled && ex * dx + ey * dy <= 0.0))) {
        *x = xd; *y = yd; *arrived = 1;
        return fmin(sqrt((ex * ex + ey * ey) / step2), 1.0);
    }
    *x += dx; *y += dy;
    return 1.0;
}

/* One decision step: the ownship flies direct (own_direct) or towards the course cmd_chi
 * (crabbed); the intruder holds its heading. Returns the ownship energy (J); *nmac, *min_r2. */
static double advance(row_t *r, int own_direct, double cmd_chi, int stop_on_nmac, int *nmac, double *min_r2) {
    double cmd = r->opsi, energy = 0.0;
    if (own_direct) {
        double dx = r->oxd - r->ox, dy = r->oyd - r->oy;
        if (hypot(dx, dy) > EPS_DIST_M) cmd = crab(course_of(dx, dy), r->va_o, r->wx, r->wy);
    } else {
        cmd = crab(cmd_chi, r->va_o, r->wx, r->wy);
    }
    int settled = 0;
    *nmac = 0;
    *min_r2 = INFINITY;
    for (int k = 0; k < N_SUBSTEPS; k++) {
        if (!r->own_arr) {
            double turn = wrap(cmd - r->opsi);
            if (settled || fabs(turn) <= MAX_TURN_RAD) { r->opsi = cmd; settled = 1; }
            else r->opsi += turn > 0 ? MAX_TURN_RAD : -MAX_TURN_RAD;
            double dx = (r->va_o * sin(r->opsi) + r->wx) * SUBSTEP_S, dy = (r->va_o * cos(r->opsi) + r->wy) * SUBSTEP_S;
            int arrived = 0;
            double frac = move(&r->ox, &r->oy, dx, dy, r->oxd, r->oyd, own_direct, settled, &arrived);
            energy += r->p_w * SUBSTEP_S * frac;
            r->path += hypot(dx, dy) * frac;
            if (arrived) { r->own_arr = 1; r->arrival_t = ((double)r->n_sub + frac) * SUBSTEP_S; }
        }
        if (!r->intr_arr) {
            double dx = (r->va_i * sin(r->ipsi) + r->wx) * SUBSTEP_S, dy = (r->va_i * cos(r->ipsi) + r->wy) * SUBSTEP_S;
            move(&r->ix, &r->iy, dx, dy, r->ixd, r->iyd, 1, 1, &r->intr_arr);
        }
        r->n_sub++;
        if (!r->intr_arr) {
            double rx = r->ix - r->ox, ry = r->iy - r->oy, r2 = rx * rx + ry * ry;
            *min_r2 = fmin(*min_r2, r2);
            if (r2 < NMAC_R_M * NMAC_R_M && vertical_overlap(r)) {
                *nmac = 1;
                if (stop_on_nmac) break;
            }
        }
        if (r->own_arr && !stop_on_nmac) break;
    }
    r->energy += energy;
    return energy;
}

static void reset_row(row_t *r, const float *sc) { /* sc: the 16 values of SCENARIO_NAMES */
    int decisions = r->decisions_total;
    memset(r, 0, sizeof *r);
    r->decisions_total = decisions;
    r->ox = sc[0]; r->oy = sc[1]; r->oxd = sc[2]; r->oyd = sc[3]; r->va_o = sc[4]; r->alt_o = sc[5];
    r->ix = sc[6]; r->iy = sc[7]; r->ixd = sc[8]; r->iyd = sc[9]; r->va_i = sc[10]; r->alt_i = sc[11];
    r->wx = sc[12]; r->wy = sc[13]; r->cpx = sc[14]; r->cpy = sc[15];
    double ux = r->oxd - r->ox, uy = r->oyd - r->oy, route = hypot(ux, uy);
    double jx = r->ixd - r->ix, jy = r->iyd - r->iy, route_i = hypot(jx, jy);
    r->route_psi = course_of(ux, uy);
    /* the intruder's route points to the right of the ownship's: it comes from the left */
    r->mirror = (jx * uy - jy * ux) > 0.0 ? -1.0 : 1.0;
    r->opsi = crab(r->route_psi, r->va_o, r->wx, r->wy);
    r->ipsi = crab(course_of(jx, jy), r->va_i, r->wx, r->wy);
    r->p_w = power_level_w(r->va_o);
    double gs_o = ((r->va_o * sin(r->opsi) + r->wx) * ux + (r->va_o * cos(r->opsi) + r->wy) * uy) / route;
    double gs_i = ((r->va_i * sin(r->ipsi) + r->wx) * jx + (r->va_i * cos(r->ipsi) + r->wy) * jy) / route_i;
    r->route_e = r->p_w * route / gs_o;
    r->intr_leave_t = route_i / gs_i;
    r->min_sep_conn = r->min_sep_after = INFINITY;
    r->arrival_t = r->end_t = r->connect_t = -1.0;
    r->last_action = -1;
    r->phase = PHASE_APPROACH;
    for (;;) {
        if (detect(r)) {
            r->phase = PHASE_CONNECTED;
            r->connect_t = now_s(r);
            r->connect_tc = r->tc;
            r->min_sep_conn = r->range;
            return;
        }
        if (r->own_arr || now_s(r) >= SIM_LIMIT_S) { r->phase = PHASE_NO_CONFLICT; return; }
        int nmac;
        double min_r2;
        advance(r, 1, 0.0, 0, &nmac, &min_r2);
    }
}

static void step_row(row_t *r, int action) {
    double off_deg = r->mirror * (double)(action - CENTER_ACTION);
    double d0 = hypot(r->oxd - r->ox, r->oyd - r->oy);
    double gvx, gvy, t_togo0, t_togo1;
    direct_leg(r, &gvx, &gvy, &t_togo0);     /* time of the direct leg before the step */
    int nmac;
    double min_r2;
    double e = advance(r, 0, r->route_psi + off_deg * DEG, 1, &nmac, &min_r2);
    double d1 = hypot(r->oxd - r->ox, r->oyd - r->oy);
    r->steps++;
    r->decisions_total++;
    r->last_action = action;
    r->offset_deg = off_deg;
    r->agent_t = r->steps * DECISION_S;
    if (min_r2 < INFINITY) r->min_sep_conn = fmin(r->min_sep_conn, sqrt(min_r2));
    detect(r);
    r->term = r->resolved = 0;
    double tc_end = r->tc;
    if (nmac) { r->term = 1; tc_end = 0.0; }
    else if (line_of_sight_clear(r)) { r->term = 1; r->resolved = 1; }
    r->trunc = !r->term && (r->agent_t >= AGENT_LIMIT_S - TIME_SLACK_S || now_s(r) >= SIM_LIMIT_S - TIME_SLACK_S);
    r->nmac = nmac;
    r->reward = g_cfg.w_energy * e / g_cfg.energy_unit_j + g_cfg.w_progress * (d0 - d1) / g_cfg.distance_unit_m;
    /* energy-to-go potential (docs/rewards.md): the change of the direct leg's energy at cruise power */
    direct_leg(r, &gvx, &gvy, &t_togo1);
    r->reward += g_cfg.w_energy_to_go * r->p_w * (t_togo1 - t_togo0) / g_cfg.energy_unit_j;
    r->extra_e = 0.0;
    if (r->term || r->trunc) {
        double vx, vy, t_direct;
        direct_leg(r, &vx, &vy, &t_direct);
        r->extra_e = r->energy + r->p_w * t_direct - r->route_e;
        r->phase = PHASE_ENDED;
        r->end_t = now_s(r);
        r->end_tc = tc_end;
    }
    if (r->term)
        r->reward += g_cfg.terminal_base + (tc_end < g_cfg.late_threshold_s ? g_cfg.w_late : 0.0)
                     + g_cfg.w_extra_energy * r->extra_e / g_cfg.energy_unit_j + g_cfg.w_nmac * nmac;
    r->step_e = e;
    r->step_prog = d0 - d1;
}

static void flyout_row(row_t *r, unsigned long max_steps) {
    r->phase = PHASE_FLYOUT;
    for (unsigned long n = 0; (max_steps == 0 || n < max_steps) && !r->own_arr && now_s(r) < SIM_LIMIT_S - TIME_SLACK_S; n++) {
        int nmac;
        double min_r2;
        advance(r, 1, 0.0, 0, &nmac, &min_r2);
        if (min_r2 < INFINITY) {
            r->min_sep_after = fmin(r->min_sep_after, sqrt(min_r2));
            if (min_r2 < RESOLVE_R_M * RESOLVE_R_M && vertical_overlap(r)) r->los_after = 1;
        }
        if (nmac) r->nmac_after = 1;
    }
    if (r->own_arr || now_s(r) >= SIM_LIMIT_S - TIME_SLACK_S) r->phase = PHASE_FLYOUT_DONE;
    detect(r);
}

/* The Table-2 observation (docs/spec.md 4.1): route frame, mirrored, scaled to [-1, 1]. */
static void observe(const row_t *r, float *o, const int *oc) {
    static const double lo[10] = {0, 0, -4000, -4000, -4200, -4200, -4200, -4200, -40, -40};
    static const double hi[10] = {4100, 180, 4000, 4000, 4200, 4200, 4200, 4200, 40, 40};
    double ux = sin(r->route_psi), uy = cos(r->route_psi), nx = uy, ny = -ux, m = r->mirror;
    double ovx, ovy, ivx, ivy;
    own_velocity(r, &ovx, &ovy);
    intr_velocity(r, &ivx, &ivy);
    double px = r->ox - r->cpx, py = r->oy - r->cpy, t = fmax(r->tcpa, 0.0);
    double cx = px + ovx * t, cy = py + ovy * t, rx = r->ix - r->ox, ry = r->iy - r->oy;
    double vx = ivx - ovx, vy = ivy - ovy;
    double f[10] = {now_s(r), r->tc, m * (px * nx + py * ny), px * ux + py * uy, m * (cx * nx + cy * ny),
                    cx * ux + cy * uy, m * (rx * nx + ry * ny), rx * ux + ry * uy, m * (vx * nx + vy * ny),
                    vx * ux + vy * uy};
    for (int k = 0; k < 10; k++) o[oc[k]] = (float)fmax(-1.0, fmin(1.0, 2.0 * (f[k] - lo[k]) / (hi[k] - lo[k]) - 1.0));
}

/* The columns the model writes, found by name in HELLO: (name, value of row r). */
#define STATE_OUT(X) \
    X(route_ux, sin(r->route_psi)) X(route_uy, cos(r->route_psi)) X(mirror, r->mirror) \
    X(own_power_w, r->p_w) X(route_energy_j, r->route_e) X(intr_arrival_time_s, r->intr_leave_t) \
    X(own_x, r->ox) X(own_y, r->oy) X(own_hx, sin(r->opsi)) X(own_hy, cos(r->opsi)) \
    X(intr_x, r->ix) X(intr_y, r->iy) X(intr_hx, sin(r->ipsi)) X(intr_hy, cos(r->ipsi)) \
    X(time_s, now_s(r)) X(agent_time_s, r->agent_t) X(own_energy_j, r->energy) \
    X(dist_to_dest_m, hypot(r->oxd - r->ox, r->oyd - r->oy)) X(own_path_m, r->path) X(offset_deg, r->offset_deg) \
    X(range_m, r->range) X(t_cpa_s, r->tcpa) X(d_cpa_m, r->dcpa) X(t_in_s, r->tin) X(t_out_s, r->tout) \
    X(time_to_conflict_s, r->tc) X(connect_time_s, r->connect_t) X(connect_tc_s, r->connect_tc) \
    X(min_sep_connected_m, r->min_sep_conn) X(min_sep_after_m, r->min_sep_after) X(end_time_s, r->end_t) \
    X(end_tc_s, r->end_tc) X(arrival_time_s, r->arrival_t) X(step_energy_j, r->step_e) \
    X(step_progress_m, r->step_prog) X(extra_energy_j, r->extra_e) X(reward, r->reward)
#define FLAGS_OUT(X) \
    X(phase, r->phase) X(terminated, r->term) X(truncated, r->trunc) X(resolved, r->resolved) X(nmac, r->nmac) \
    X(own_arrived, r->own_arr) X(intr_arrived, r->intr_arr) X(steps, r->steps) X(substeps, (int32_t)r->n_sub) \
    X(last_action, r->last_action) X(los_after, r->los_after) X(nmac_after, r->nmac_after) \
    X(decisions_total, r->decisions_total)
#define COUNT(name, expr) +1
enum { N_STATE_OUT = 0 STATE_OUT(COUNT), N_FLAGS_OUT = 0 FLAGS_OUT(COUNT) };
static const char *SCENARIO_NAMES[16] = {"own_x0", "own_y0", "own_xd", "own_yd", "own_airspeed", "own_alt",
                                         "intr_x0", "intr_y0", "intr_xd", "intr_yd", "intr_airspeed", "intr_alt",
                                         "wind_x", "wind_y", "cp_x", "cp_y"};
static const char *OBS_NAMES[10] = {"sim_time", "time_to_conflict", "own_x", "own_y", "conflict_x", "conflict_y",
                                    "rel_x", "rel_y", "rel_vx", "rel_vy"};
static int g_state_out[N_STATE_OUT], g_flags_out[N_FLAGS_OUT], g_scen_in[16], g_obs_out[10];

static void find_columns(uint32_t seq) {
    int k = 0;
#define FIND_S(name, expr) g_state_out[k++] = need_col(seq, "state", #name);
    STATE_OUT(FIND_S)
    k = 0;
#define FIND_F(name, expr) g_flags_out[k++] = need_col(seq, "flags", #name);
    FLAGS_OUT(FIND_F)
    for (k = 0; k < 16; k++) g_scen_in[k] = need_col(seq, "scenarios", SCENARIO_NAMES[k]);
    for (k = 0; k < 10; k++) g_obs_out[k] = need_col(seq, "obs", OBS_NAMES[k]);
}

static void write_row(const row_t *r, float *s, int32_t *f, float *o) {
    int k = 0;
#define PUT_S(name, expr) s[g_state_out[k++]] = (float)(expr);
    STATE_OUT(PUT_S)
    k = 0;
#define PUT_F(name, expr) f[g_flags_out[k++]] = (int32_t)(expr);
    FLAGS_OUT(PUT_F)
    observe(r, o, g_obs_out);
}

/* ------------------------------------------------------------------------ main --- */
int main(int argc, char **argv) {
    if (argc != 2) { fprintf(stderr, "usage: %s FIFO_DIR\n", argv[0]); return EXIT_STARTUP; }
    if (strlen(argv[1]) > 3000) { fprintf(stderr, "FIFO_DIR is too long\n"); return EXIT_STARTUP; }
    snprintf(g_dir, sizeof g_dir, "%s", argv[1]);
    snprintf(g_to_sim, sizeof g_to_sim, "%s/to_sim.fifo", g_dir);
    snprintf(g_to_agent, sizeof g_to_agent, "%s/to_agent.fifo", g_dir);
    snprintf(g_info, sizeof g_info, "%s/server.info", g_dir);
    snprintf(g_info_tmp, sizeof g_info_tmp, "%s/server.info.tmp", g_dir);
    signal(SIGPIPE, SIG_IGN);
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGTERM, &sa, NULL); sigaction(SIGINT, &sa, NULL); sigaction(SIGHUP, &sa, NULL);
    atexit(cleanup);

    mkdir(g_dir, 0700);
    recover_dir();
    g_listening = 1;
    if (mkfifo(g_to_sim, 0600) || mkfifo(g_to_agent, 0600)) die(EXIT_STARTUP, "mkfifo: %s", strerror(errno));
    g_rfd = open(g_to_sim, O_RDONLY | O_NONBLOCK);
    if (g_rfd < 0) die(EXIT_STARTUP, "open %s: %s", g_to_sim, strerror(errno));
    write_info();
    logmsg("listening on %s", g_dir);

    /* ---- handshake ---- */
    msg_t m;
    while (recv_msg(&m) != 0) { /* a writer came and went without a message: reopen, keep listening */
        close(g_rfd);
        g_rfd = open(g_to_sim, O_RDONLY | O_NONBLOCK);
    }
    if (m.version != PROTOCOL_VERSION)
        refuse(m.seq, "protocol version mismatch: the client speaks version %u, the C peer speaks version %d",
               m.version, PROTOCOL_VERSION);
    if (m.type != HELLO) refuse(m.seq, "expected HELLO as the first message, got type %u", m.type);
    long batch = -1;
    unsigned long long total = 0;
    char device[64] = "";
    const char *config_json = NULL;
    for (char *line = strtok(m.body, "\n"); line; line = strtok(NULL, "\n")) {
        int pid;
        if (sscanf(line, "client_pid %d", &pid) == 1) g_client_pid = pid;
        else if (sscanf(line, "batch_size %ld", &batch) == 1) {}
        else if (sscanf(line, "device %63s", device) == 1) {}
        else if (sscanf(line, "total_bytes %llu", &total) == 1) {}
        else if (!strncmp(line, "config ", 7)) config_json = line + 7;
        else if (!strncmp(line, "buffer ", 7)) {
            if (g_nbufs == MAX_BUFS) refuse(m.seq, "too many buffers");
            buf_t *b = &g_bufs[g_nbufs++];
            char shape[64];
            if (sscanf(line, "buffer %31s %15s %llu %llu %63s", b->name, b->dtype, &b->offset, &b->nbytes, shape) != 5)
                refuse(m.seq, "malformed line '%s'", line);
            b->ndim = sscanf(shape, "%lux%lu", &b->d0, &b->d1);
        } else if (!strncmp(line, "column ", 7)) {
            if (g_ncols == MAX_COLS) refuse(m.seq, "too many columns");
            if (sscanf(line, "column %31s %d %63s", g_cols[g_ncols].buffer, &g_cols[g_ncols].index,
                       g_cols[g_ncols].name) != 3)
                refuse(m.seq, "malformed line '%s'", line);
            g_ncols++;
        }
    }
    uint32_t hello_seq = m.seq;
    open_to_agent();
    if (batch < 1) refuse(hello_seq, "HELLO: batch_size missing or < 1");
    if (strcmp(device, "cpu")) refuse(hello_seq, "device: the client wants %s, the C peer runs on cpu only", device);
    if (total == 0) refuse(hello_seq, "HELLO: total_bytes missing");
    char why[256];
    if (!config_json) refuse(hello_seq, "HELLO: config missing");
    if (parse_config(config_json, why, sizeof why)) refuse(hello_seq, "%s", why);
    free(m.body); /* config_json pointed into it */
    unsigned long B = (unsigned long)batch;
    buf_t *bp = need_buf(hello_seq, "params", "float32", 1, 0, total);
    buf_t *bs = need_buf(hello_seq, "state", "float32", 2, B, total);
    buf_t *bf = need_buf(hello_seq, "flags", "int32", 2, B, total);
    buf_t *bo = need_buf(hello_seq, "obs", "float32", 2, B, total);
    buf_t *ba = need_buf(hello_seq, "action", "int64", 1, B, total);
    buf_t *bc = need_buf(hello_seq, "scenarios", "float32", 2, B, total);
    buf_t *bm = need_buf(hello_seq, "mask", "uint8", 1, B, total);
    const char *two_d[] = {"state", "flags", "obs", "scenarios"};
    buf_t *two_d_bufs[] = {bs, bf, bo, bc};
    for (int k = 0; k < 4; k++)
        if ((unsigned long)col_count(two_d[k]) != two_d_bufs[k]->d1)
            refuse(hello_seq, "layout mismatch: buffer %s has %lu columns but %d are named", two_d[k],
                   two_d_bufs[k]->d1, col_count(two_d[k]));
    for (unsigned long k = 0; k < bc->d1; k++) { /* state begins with the scenario columns */
        const char *a = col_name("scenarios", (int)k), *b = col_name("state", (int)k);
        if (!a || !b || strcmp(a, b))
            refuse(hello_seq, "layout mismatch: state column %lu is '%s', scenarios column %lu is '%s'", k,
                   b ? b : "(none)", k, a ? a : "(none)");
    }
    find_columns(hello_seq);
    int p_dt = need_col(hello_seq, "params", "decision_dt"), p_na = need_col(hello_seq, "params", "n_actions");
    int p_c = need_col(hello_seq, "params", "center_action");
    row_t *rows = calloc(B, sizeof(row_t));
    if (!rows) refuse(hello_seq, "out of memory for %lu rows", B);

    /* ---- the shared block ---- */
    snprintf(g_shm_name, sizeof g_shm_name, "/fe3lite-cpeer-%d", (int)getpid());
    int fd = shm_open(g_shm_name, O_CREAT | O_EXCL | O_RDWR, 0600);
    if (fd < 0) { g_shm_name[0] = 0; refuse(hello_seq, "shm_open: %s", strerror(errno)); }
    if (ftruncate(fd, (off_t)total) != 0) refuse(hello_seq, "ftruncate: %s", strerror(errno));
    char *base = mmap(NULL, total, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
    close(fd);
    if (base == MAP_FAILED) refuse(hello_seq, "mmap: %s", strerror(errno));
    write_info();
    float *params = (float *)(base + bp->offset);
    float *state = (float *)(base + bs->offset);
    int32_t *flags = (int32_t *)(base + bf->offset);
    float *obs = (float *)(base + bo->offset);
    int64_t *action = (int64_t *)(base + ba->offset);
    float *scen = (float *)(base + bc->offset);
    uint8_t *mask = (uint8_t *)(base + bm->offset);
    const unsigned long NS = bs->d1, NF = bf->d1, NO = bo->d1, NC = bc->d1;
    const int n_actions = N_ACTIONS, center = CENTER_ACTION;
    params[p_dt] = (float)DECISION_S; params[p_na] = (float)n_actions; params[p_c] = (float)center;

    char welcome[1024];
    snprintf(welcome, sizeof welcome,
             "server_pid %d\nbatch_size %lu\ndevice cpu\nn_actions %d\ntotal_bytes %llu\nmemory posix_shm\n"
             "shm_name %s\nend\n", (int)getpid(), B, n_actions, total, g_shm_name);
    send_msg(WELCOME, hello_seq, 0, welcome);
    logmsg("serving client pid %d: batch_size %lu", (int)g_client_pid, B);

    /* ---- the session ---- */
    int first = 1;
    for (;;) {
        if (recv_msg(&m) != 0) die(EXIT_PEER, "client pid %d is gone (pipe closed or process ended)", (int)g_client_pid);
        if (first) { shm_unlink(g_shm_name); g_shm_name[0] = 0; write_info(); first = 0; }
        if (m.version != PROTOCOL_VERSION) die(EXIT_PEER, "message of protocol version %u", m.version);
        if (m.type == REFUSE) die(EXIT_HANDSHAKE, "the client refused the handshake: %s", m.body);
        free(m.body);
        char err[512] = "";
        if (m.type == STEP) {
            if (m.arg & FLAG_VALIDATE)
                for (unsigned long i = 0; i < B && !err[0]; i++)
                    if (action[i] < 0 || action[i] >= n_actions)
                        snprintf(err, sizeof err, "ValueError: action[%lu] = %lld is out of range: must be an index "
                                 "in 0..%d (heading offset index - %d deg)", i, (long long)action[i], n_actions - 1, center);
            for (unsigned long i = 0; i < B && !err[0]; i++) {
                rows[i].phase = flags[i * NF + g_flags_out[0]]; /* the agent may set a row's phase */
                if (rows[i].phase != PHASE_CONNECTED) continue;
                step_row(&rows[i], (int)action[i]);
                write_row(&rows[i], state + i * NS, flags + i * NF, obs + i * NO);
            }
        } else if (m.type == RESET) {
            if (m.arg & FLAG_VALIDATE)
                for (unsigned long i = 0; i < B && !err[0]; i++)
                    for (unsigned long k = 0; k < NC && mask[i]; k++)
                        if (!isfinite(scen[i * NC + k]))
                            snprintf(err, sizeof err, "ScenarioError: scenarios.%s[%lu] = %g: must be finite",
                                     col_name("scenarios", (int)k), i, (double)scen[i * NC + k]);
            for (unsigned long i = 0; i < B && !err[0]; i++) {
                if (!mask[i]) continue;
                memcpy(state + i * NS, scen + i * NC, NC * sizeof(float)); /* state begins with the scenario */
                float sc[16];
                for (int k = 0; k < 16; k++) sc[k] = scen[i * NC + g_scen_in[k]];
                reset_row(&rows[i], sc);
                write_row(&rows[i], state + i * NS, flags + i * NF, obs + i * NO);
            }
        } else if (m.type == FLYOUT) {
            for (unsigned long i = 0; i < B; i++) {
                rows[i].phase = flags[i * NF + g_flags_out[0]];
                if (!mask[i] || (rows[i].phase != PHASE_ENDED && rows[i].phase != PHASE_FLYOUT)) continue;
                flyout_row(&rows[i], m.arg);
                write_row(&rows[i], state + i * NS, flags + i * NF, obs + i * NO);
            }
        } else if (m.type != PING && m.type != SHUTDOWN) {
            snprintf(err, sizeof err, "ProtocolError: unexpected message type %u during the session", m.type);
        }
        if (err[0]) send_msg(ERROR, m.seq, m.type, err);
        else send_msg(DONE, m.seq, m.type, NULL);
        if (m.type == SHUTDOWN) { logmsg("shutdown requested by the client"); break; }
    }
    free(rows);
    munmap(base, total);
    return EXIT_OK; /* atexit(cleanup) removes the FIFOs and server.info */
}
