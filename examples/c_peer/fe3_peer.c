/*
 * fe3_peer.c - a minimal simulator that speaks the fe3lite process-separated protocol,
 * version 1 (docs/protocol.md), on the CPU path (POSIX shared memory), with trivial dynamics.
 *
 * It is the proof that the protocol is language-neutral: written from docs/protocol.md alone,
 * it takes the simulator's side and is driven by the Python agent (fe3lite.ipc.RemoteSim).
 *
 *   build:  cc -std=c11 -O2 -Wall -Wextra -o fe3_peer fe3_peer.c -lrt
 *   run:    ./fe3_peer FIFO_DIR          (then: RemoteSim(B, fifo_dir=FIFO_DIR))
 *
 * Dynamics ("trivial", not physics), per row i, with dt = params[decision_dt]:
 *   RESET  (mask[i]):  state[i, 0:16] = scenarios[i]; own_x, own_y = own_x0, own_y0;
 *                      time_s = reward = offset_deg = 0; phase = CONNECTED; terminated =
 *                      truncated = steps = 0; obs own_x/own_y = clip(own_x/4000, own_y/4000)
 *   STEP   (phase == CONNECTED): off = action[i] - center; own_x += off; own_y += own_airspeed*dt;
 *                      time_s += dt; steps += 1; offset_deg = off; reward = -0.01*|off|;
 *                      obs as above; after TRIVIAL_STEPS steps: phase = ENDED, terminated = 1
 *   FLYOUT (mask[i], phase ENDED or FLYOUT): phase = FLYOUT_DONE
 * All arithmetic in float32, so a NumPy float32 twin reproduces it bit for bit.
 *
 * Faults: the agent dying is noticed within 50 ms (pipe hang-up, or its pid gone); the
 * segment, the FIFOs and server.info are removed on every exit path (atexit, SIGTERM/SIGINT/
 * SIGHUP); a stale directory left by a crashed run is recovered at start-up.
 */
#define _POSIX_C_SOURCE 200809L
#define _DEFAULT_SOURCE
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
#define TRIVIAL_STEPS 10

enum { HELLO = 1, WELCOME = 2, REFUSE = 3, RESET = 4, STEP = 5, FLYOUT = 6, PING = 7, SHUTDOWN = 8,
       DONE = 9, ERROR = 10 };
enum { FLAG_VALIDATE = 1 };
enum { PHASE_CONNECTED = 2, PHASE_ENDED = 3, PHASE_FLYOUT = 4, PHASE_FLYOUT_DONE = 5 };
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
    for (char *line = strtok(m.body, "\n"); line; line = strtok(NULL, "\n")) {
        int pid;
        if (sscanf(line, "client_pid %d", &pid) == 1) g_client_pid = pid;
        else if (sscanf(line, "batch_size %ld", &batch) == 1) {}
        else if (sscanf(line, "device %63s", device) == 1) {}
        else if (sscanf(line, "total_bytes %llu", &total) == 1) {}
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
    free(m.body);
    uint32_t hello_seq = m.seq;
    open_to_agent();
    if (batch < 1) refuse(hello_seq, "HELLO: batch_size missing or < 1");
    if (strcmp(device, "cpu")) refuse(hello_seq, "device: the client wants %s, the C peer runs on cpu only", device);
    if (total == 0) refuse(hello_seq, "HELLO: total_bytes missing");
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
    int s_own_x0 = need_col(hello_seq, "state", "own_x0"), s_own_y0 = need_col(hello_seq, "state", "own_y0");
    int s_air = need_col(hello_seq, "state", "own_airspeed");
    int s_x = need_col(hello_seq, "state", "own_x"), s_y = need_col(hello_seq, "state", "own_y");
    int s_t = need_col(hello_seq, "state", "time_s"), s_r = need_col(hello_seq, "state", "reward");
    int s_off = need_col(hello_seq, "state", "offset_deg");
    int f_ph = need_col(hello_seq, "flags", "phase"), f_term = need_col(hello_seq, "flags", "terminated");
    int f_trunc = need_col(hello_seq, "flags", "truncated"), f_steps = need_col(hello_seq, "flags", "steps");
    int f_last = need_col(hello_seq, "flags", "last_action");
    int o_x = need_col(hello_seq, "obs", "own_x"), o_y = need_col(hello_seq, "obs", "own_y");
    int p_dt = need_col(hello_seq, "params", "decision_dt"), p_na = need_col(hello_seq, "params", "n_actions");
    int p_c = need_col(hello_seq, "params", "center_action");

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
    const int n_actions = 91, center = 45;
    params[p_dt] = 1.0f; params[p_na] = (float)n_actions; params[p_c] = (float)center;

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
        const float dt = params[p_dt];
        if (m.type == STEP) {
            if (m.arg & FLAG_VALIDATE)
                for (unsigned long i = 0; i < B && !err[0]; i++)
                    if (action[i] < 0 || action[i] >= n_actions)
                        snprintf(err, sizeof err, "ValueError: action[%lu] = %lld is out of range: must be an index "
                                 "in 0..%d (heading offset index - %d deg)", i, (long long)action[i], n_actions - 1, center);
            for (unsigned long i = 0; i < B && !err[0]; i++) {
                float *s = state + i * NS;
                int32_t *f = flags + i * NF;
                if (f[f_ph] != PHASE_CONNECTED) continue;
                float off = (float)(action[i] - center);
                s[s_x] = s[s_x] + off;
                s[s_y] = s[s_y] + s[s_air] * dt;
                s[s_t] = s[s_t] + dt;
                s[s_off] = off;
                s[s_r] = -0.01f * fabsf(off);
                f[f_steps] += 1;
                f[f_last] = (int32_t)action[i];
                obs[i * NO + o_x] = fmaxf(-1.0f, fminf(1.0f, s[s_x] / 4000.0f));
                obs[i * NO + o_y] = fmaxf(-1.0f, fminf(1.0f, s[s_y] / 4000.0f));
                if (f[f_steps] >= TRIVIAL_STEPS) { f[f_ph] = PHASE_ENDED; f[f_term] = 1; }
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
                float *s = state + i * NS;
                int32_t *f = flags + i * NF;
                memcpy(s, scen + i * NC, NC * sizeof(float));
                s[s_x] = s[s_own_x0]; s[s_y] = s[s_own_y0];
                s[s_t] = 0.0f; s[s_r] = 0.0f; s[s_off] = 0.0f;
                f[f_ph] = PHASE_CONNECTED; f[f_term] = 0; f[f_trunc] = 0; f[f_steps] = 0;
                obs[i * NO + o_x] = fmaxf(-1.0f, fminf(1.0f, s[s_x] / 4000.0f));
                obs[i * NO + o_y] = fmaxf(-1.0f, fminf(1.0f, s[s_y] / 4000.0f));
            }
        } else if (m.type == FLYOUT) {
            for (unsigned long i = 0; i < B; i++) {
                int32_t *f = flags + i * NF;
                if (mask[i] && (f[f_ph] == PHASE_ENDED || f[f_ph] == PHASE_FLYOUT)) f[f_ph] = PHASE_FLYOUT_DONE;
            }
        } else if (m.type != PING && m.type != SHUTDOWN) {
            snprintf(err, sizeof err, "ProtocolError: unexpected message type %u during the session", m.type);
        }
        if (err[0]) send_msg(ERROR, m.seq, m.type, err);
        else send_msg(DONE, m.seq, m.type, NULL);
        if (m.type == SHUTDOWN) { logmsg("shutdown requested by the client"); break; }
    }
    munmap(base, total);
    return EXIT_OK; /* atexit(cleanup) removes the FIFOs and server.info */
}
