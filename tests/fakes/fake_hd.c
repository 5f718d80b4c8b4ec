/*
 * A fake libHD.so (OpenHaptics HDAPI) for the TouchDevice tests: no device, no driver, no SDK.
 *
 * It exports the HDAPI entry points that pyOpenHaptics 1.0.1 and dualtwin.haptics.touch call, with the
 * real hdDefines.h / hdScheduler.h types and constant values, over a simulated Geomagic Touch whose state
 * the test sets through the extra fake_hd_* functions at the bottom. The scheduler really runs the
 * scheduled servo callbacks in a pthread at the scheduler rate (1 kHz by default) until hdStopScheduler,
 * which joins it, so no callback runs after it returns.
 *
 * Where HDAPI's behaviour is not documented the fake is strict rather than lenient (an unbalanced frame,
 * disabling a device while the scheduler runs, an unknown enum all push an error), and it never invents a
 * force: a frame that sets none keeps the last committed one, so a caller that wants zero must send zero.
 *
 * Build: cc -shared -fPIC -O2 -o libHD.so fake_hd.c -lpthread
 */
#define _GNU_SOURCE
#include <errno.h>
#include <pthread.h>
#include <stddef.h>
#include <stdio.h>
#include <string.h>
#include <time.h>

#define EXPORT __attribute__((visibility("default")))

/* hdDefines.h types */
typedef unsigned int HDuint;
typedef unsigned char HDboolean;
typedef unsigned long HDulong;
typedef unsigned short HDushort;
typedef int HDint;
typedef double HDdouble;
typedef unsigned int HDerror;
typedef unsigned int HDenum;
typedef const char *HDstring;
typedef unsigned int HHD;
typedef struct {
    HDerror errorCode;
    int internalErrorCode;
    HHD hHD;
} HDErrorInfo;

/* hdScheduler.h types */
typedef unsigned int HDCallbackCode;
typedef unsigned long HDSchedulerHandle;
typedef HDCallbackCode (*HDSchedulerCallback)(void *pUserData);
#define HD_CALLBACK_DONE 0
#define HD_CALLBACK_CONTINUE 1

/* hdDefines.h error codes */
#define HD_SUCCESS 0x0000
#define HD_INVALID_ENUM 0x0100
#define HD_INVALID_VALUE 0x0101
#define HD_INVALID_OPERATION 0x0102
#define HD_BAD_HANDLE 0x0104
#define HD_DEVICE_ALREADY_INITIATED 0x0301
#define HD_ILLEGAL_BEGIN 0x0400
#define HD_ILLEGAL_END 0x0401
#define HD_SCHEDULER_FULL 0x0501

/* hdDefines.h get/set parameters */
#define HD_CURRENT_BUTTONS 0x2000
#define HD_CURRENT_POSITION 0x2050
#define HD_CURRENT_TRANSFORM 0x2052
#define HD_CURRENT_JOINT_ANGLES 0x2100
#define HD_CURRENT_GIMBAL_ANGLES 0x2150
#define HD_LAST_BUTTONS 0x2200
#define HD_LAST_POSITION 0x2250
#define HD_LAST_TRANSFORM 0x2252
#define HD_LAST_JOINT_ANGLES 0x2300
#define HD_LAST_GIMBAL_ANGLES 0x2350
#define HD_DEVICE_MODEL_TYPE 0x2501
#define HD_DEVICE_DRIVER_VERSION 0x2502
#define HD_DEVICE_VENDOR 0x2503
#define HD_DEVICE_SERIAL_NUMBER 0x2504
#define HD_MAX_WORKSPACE_DIMENSIONS 0x2550
#define HD_USABLE_WORKSPACE_DIMENSIONS 0x2551
#define HD_INPUT_DOF 0x2553
#define HD_OUTPUT_DOF 0x2554
#define HD_UPDATE_RATE 0x2600
#define HD_NOMINAL_MAX_FORCE 0x2603
#define HD_NOMINAL_MAX_CONTINUOUS_FORCE 0x2604
#define HD_CURRENT_FORCE 0x2700
#define HD_LAST_FORCE 0x2800

/* hdDefines.h capabilities: HD_FORCE_OUTPUT 0x4000 .. HD_ONE_FRAME_LIMIT 0x4004 */
#define HD_FORCE_OUTPUT 0x4000
#define HD_CAPABILITY_LAST 0x4004

#define HD_INVALID_HANDLE 0xFFFFFFFFu
#define FAKE_HANDLE 1u
#define MAX_CALLBACKS 16
#define MAX_ERRORS 32

typedef struct {
    HDSchedulerCallback function;
    void *user_data;
    HDSchedulerHandle handle;
    int active;
} Callback;

/* Everything below is guarded by g_lock, which is never held while a callback runs. */
static pthread_mutex_t g_lock = PTHREAD_MUTEX_INITIALIZER;
static pthread_cond_t g_done = PTHREAD_COND_INITIALIZER; /* a callback finished: for synchronous calls */

static double g_transform[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1}; /* column-major, mm */
static double g_gimbals_rad[3];
static double g_joints_rad[3];
static int g_buttons;
static double g_force_committed_n[3];
static double g_force_pending_n[3];
static int g_in_frame;
/* The Touch's usable box is not centred on the HDAPI origin in this fake, so centring is exercised. */
static double g_usable_workspace_mm[6] = {-80.0, -50.0, -55.0, 80.0, 70.0, 15.0};
static double g_max_workspace_mm[6] = {-210.0, -110.0, -85.0, 210.0, 205.0, 130.0};

static int g_device_open;
static HHD g_current = HD_INVALID_HANDLE;
static HDerror g_fail_next_init;
static char g_last_device_name[128];
static unsigned int g_capabilities; /* bit i: capability 0x4000 + i enabled */

static HDErrorInfo g_errors[MAX_ERRORS];
static int g_error_count;

static Callback g_callbacks[MAX_CALLBACKS];
static HDSchedulerHandle g_next_handle = 1;
static HDulong g_rate_hz = 1000;
static int g_running;
static int g_paused;
static pthread_t g_thread;
static unsigned long g_callback_count;
static unsigned long g_frame_count;

static void push_error_locked(HDerror code) {
    if (g_error_count < MAX_ERRORS) {
        g_errors[g_error_count].errorCode = code;
        g_errors[g_error_count].internalErrorCode = (int)code;
        g_errors[g_error_count].hHD = g_current;
        g_error_count++;
    }
}

static void push_error(HDerror code) {
    pthread_mutex_lock(&g_lock);
    push_error_locked(code);
    pthread_mutex_unlock(&g_lock);
}

static void copy3(double *out, const double *in) { memcpy(out, in, 3 * sizeof(double)); }

/* ---------------------------------------------------------------- devices (hdDevice.h) */

EXPORT HHD hdInitDevice(HDstring pConfigName) {
    pthread_mutex_lock(&g_lock);
    snprintf(g_last_device_name, sizeof g_last_device_name, "%s", pConfigName ? pConfigName : "");
    HHD result = HD_INVALID_HANDLE;
    if (g_fail_next_init != HD_SUCCESS) {
        HHD saved = g_current;
        g_current = HD_INVALID_HANDLE;
        push_error_locked(g_fail_next_init);
        g_current = saved;
        g_fail_next_init = HD_SUCCESS;
    } else if (g_device_open) {
        push_error_locked(HD_DEVICE_ALREADY_INITIATED);
    } else {
        g_device_open = 1;
        g_current = FAKE_HANDLE;
        g_capabilities = 0;
        result = FAKE_HANDLE;
    }
    pthread_mutex_unlock(&g_lock);
    return result;
}

EXPORT HHD hdGetCurrentDevice(void) {
    pthread_mutex_lock(&g_lock);
    HHD current = g_current;
    pthread_mutex_unlock(&g_lock);
    return current;
}

EXPORT void hdMakeCurrentDevice(HHD hHD) {
    pthread_mutex_lock(&g_lock);
    if (g_device_open && hHD == FAKE_HANDLE)
        g_current = hHD;
    else
        push_error_locked(HD_BAD_HANDLE);
    pthread_mutex_unlock(&g_lock);
}

static void stop_scheduler(void);

EXPORT void hdDisableDevice(HHD hHD) {
    pthread_mutex_lock(&g_lock);
    int bad = !g_device_open || hHD != FAKE_HANDLE;
    int running = g_running;
    if (bad) push_error_locked(HD_BAD_HANDLE);
    /* HDAPI wants the scheduler stopped first; the fake stops it anyway so that it stays bounded. */
    if (running) push_error_locked(HD_INVALID_OPERATION);
    pthread_mutex_unlock(&g_lock);
    if (bad) return;
    if (running) stop_scheduler();
    pthread_mutex_lock(&g_lock);
    g_device_open = 0;
    g_current = HD_INVALID_HANDLE;
    g_capabilities = 0;
    g_in_frame = 0;
    pthread_mutex_unlock(&g_lock);
}

EXPORT void hdBeginFrame(HHD hHD) {
    pthread_mutex_lock(&g_lock);
    if (!g_device_open || hHD != FAKE_HANDLE) {
        push_error_locked(HD_BAD_HANDLE);
    } else if (g_in_frame) {
        push_error_locked(HD_ILLEGAL_BEGIN);
    } else {
        g_in_frame = 1;
        copy3(g_force_pending_n, g_force_committed_n);
    }
    pthread_mutex_unlock(&g_lock);
}

EXPORT void hdEndFrame(HHD hHD) {
    pthread_mutex_lock(&g_lock);
    if (!g_device_open || hHD != FAKE_HANDLE) {
        push_error_locked(HD_BAD_HANDLE);
    } else if (!g_in_frame) {
        push_error_locked(HD_ILLEGAL_END);
    } else {
        g_in_frame = 0;
        copy3(g_force_committed_n, g_force_pending_n);
        g_frame_count++;
    }
    pthread_mutex_unlock(&g_lock);
}

EXPORT HDErrorInfo hdGetError(void) {
    HDErrorInfo info = {HD_SUCCESS, 0, HD_INVALID_HANDLE};
    pthread_mutex_lock(&g_lock);
    if (g_error_count > 0) info = g_errors[--g_error_count]; /* a stack: the newest error first */
    pthread_mutex_unlock(&g_lock);
    return info;
}

static int capability_bit(HDenum cap) {
    return (cap >= HD_FORCE_OUTPUT && cap <= HD_CAPABILITY_LAST) ? (int)(cap - HD_FORCE_OUTPUT) : -1;
}

EXPORT void hdEnable(HDenum cap) {
    pthread_mutex_lock(&g_lock);
    int bit = capability_bit(cap);
    if (!g_device_open) push_error_locked(HD_BAD_HANDLE);
    else if (bit < 0) push_error_locked(HD_INVALID_ENUM);
    else g_capabilities |= 1u << bit;
    pthread_mutex_unlock(&g_lock);
}

EXPORT void hdDisable(HDenum cap) {
    pthread_mutex_lock(&g_lock);
    int bit = capability_bit(cap);
    if (!g_device_open) push_error_locked(HD_BAD_HANDLE);
    else if (bit < 0) push_error_locked(HD_INVALID_ENUM);
    else g_capabilities &= ~(1u << bit);
    pthread_mutex_unlock(&g_lock);
}

EXPORT HDboolean hdIsEnabled(HDenum cap) {
    pthread_mutex_lock(&g_lock);
    int bit = capability_bit(cap);
    HDboolean enabled = bit >= 0 && (g_capabilities >> bit) & 1u;
    if (bit < 0) push_error_locked(HD_INVALID_ENUM);
    pthread_mutex_unlock(&g_lock);
    return enabled;
}

EXPORT void hdGetDoublev(HDenum pname, HDdouble *params) {
    pthread_mutex_lock(&g_lock);
    if (!g_device_open) {
        push_error_locked(HD_BAD_HANDLE);
        pthread_mutex_unlock(&g_lock);
        return;
    }
    switch (pname) {
    case HD_CURRENT_POSITION:
    case HD_LAST_POSITION: copy3(params, &g_transform[12]); break;
    case HD_CURRENT_TRANSFORM:
    case HD_LAST_TRANSFORM: memcpy(params, g_transform, sizeof g_transform); break;
    case HD_CURRENT_GIMBAL_ANGLES:
    case HD_LAST_GIMBAL_ANGLES: copy3(params, g_gimbals_rad); break;
    case HD_CURRENT_JOINT_ANGLES:
    case HD_LAST_JOINT_ANGLES: copy3(params, g_joints_rad); break;
    case HD_CURRENT_FORCE: copy3(params, g_in_frame ? g_force_pending_n : g_force_committed_n); break;
    case HD_LAST_FORCE: copy3(params, g_force_committed_n); break;
    case HD_USABLE_WORKSPACE_DIMENSIONS: memcpy(params, g_usable_workspace_mm, 6 * sizeof(double)); break;
    case HD_MAX_WORKSPACE_DIMENSIONS: memcpy(params, g_max_workspace_mm, 6 * sizeof(double)); break;
    case HD_NOMINAL_MAX_FORCE: params[0] = 3.3; break;
    case HD_NOMINAL_MAX_CONTINUOUS_FORCE: params[0] = 0.88; break;
    default: push_error_locked(HD_INVALID_ENUM);
    }
    pthread_mutex_unlock(&g_lock);
}

EXPORT void hdGetIntegerv(HDenum pname, HDint *params) {
    pthread_mutex_lock(&g_lock);
    if (!g_device_open) {
        push_error_locked(HD_BAD_HANDLE);
        pthread_mutex_unlock(&g_lock);
        return;
    }
    switch (pname) {
    case HD_CURRENT_BUTTONS:
    case HD_LAST_BUTTONS: params[0] = g_buttons; break;
    case HD_UPDATE_RATE: params[0] = (HDint)g_rate_hz; break;
    case HD_INPUT_DOF: params[0] = 6; break;
    case HD_OUTPUT_DOF: params[0] = 3; break;
    default: push_error_locked(HD_INVALID_ENUM);
    }
    pthread_mutex_unlock(&g_lock);
}

EXPORT void hdSetDoublev(HDenum pname, const HDdouble *params) {
    pthread_mutex_lock(&g_lock);
    if (!g_device_open) {
        push_error_locked(HD_BAD_HANDLE);
    } else if (pname != HD_CURRENT_FORCE) {
        push_error_locked(HD_INVALID_ENUM);
    } else if (g_in_frame) {
        copy3(g_force_pending_n, params);
    } else {
        copy3(g_force_committed_n, params); /* outside a frame: straight to the motors */
    }
    pthread_mutex_unlock(&g_lock);
}

EXPORT HDstring hdGetString(HDenum pname) {
    switch (pname) {
    case HD_DEVICE_MODEL_TYPE: return "Touch";
    case HD_DEVICE_VENDOR: return "3D Systems (fake libHD)";
    case HD_DEVICE_DRIVER_VERSION: return "fake";
    case HD_DEVICE_SERIAL_NUMBER: return "FAKE00000001";
    default: push_error(HD_INVALID_ENUM); return NULL;
    }
}

/* ---------------------------------------------------------------- scheduler (hdScheduler.h) */

static void add_ns(struct timespec *t, long ns) {
    t->tv_nsec += ns;
    while (t->tv_nsec >= 1000000000L) {
        t->tv_nsec -= 1000000000L;
        t->tv_sec++;
    }
}

static int before(const struct timespec *a, const struct timespec *b) {
    return a->tv_sec < b->tv_sec || (a->tv_sec == b->tv_sec && a->tv_nsec < b->tv_nsec);
}

static void *scheduler_main(void *unused) {
    (void)unused;
    struct timespec deadline;
    clock_gettime(CLOCK_MONOTONIC, &deadline);
    for (;;) {
        pthread_mutex_lock(&g_lock);
        int running = g_running, paused = g_paused;
        long period_ns = (long)(1000000000.0 / (double)g_rate_hz);
        Callback due[MAX_CALLBACKS];
        int n = 0;
        for (int i = 0; i < MAX_CALLBACKS && !paused; i++)
            if (g_callbacks[i].active) due[n++] = g_callbacks[i];
        pthread_mutex_unlock(&g_lock);
        if (!running) break;

        for (int i = 0; i < n; i++) {
            HDCallbackCode code = due[i].function(due[i].user_data); /* no lock held: it calls back in */
            pthread_mutex_lock(&g_lock);
            g_callback_count++;
            for (int j = 0; j < MAX_CALLBACKS; j++)
                if (g_callbacks[j].active && g_callbacks[j].handle == due[i].handle && code == HD_CALLBACK_DONE)
                    g_callbacks[j].active = 0;
            pthread_cond_broadcast(&g_done);
            pthread_mutex_unlock(&g_lock);
        }

        /* A fixed-rate tick like the servo loop's; after a stall it drops the missed ticks, no burst. */
        add_ns(&deadline, period_ns);
        struct timespec now;
        clock_gettime(CLOCK_MONOTONIC, &now);
        if (before(&deadline, &now)) deadline = now;
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &deadline, NULL) == EINTR) {
        }
    }
    return NULL;
}

EXPORT void hdStartScheduler(void) {
    pthread_mutex_lock(&g_lock);
    if (!g_running) {
        g_running = 1;
        if (pthread_create(&g_thread, NULL, scheduler_main, NULL) != 0) {
            g_running = 0;
            push_error_locked(HD_INVALID_OPERATION);
        }
    }
    pthread_mutex_unlock(&g_lock);
}

static void stop_scheduler(void) {
    pthread_mutex_lock(&g_lock);
    int running = g_running;
    g_running = 0;
    pthread_cond_broadcast(&g_done);
    pthread_mutex_unlock(&g_lock);
    /* From the scheduler thread itself (a callback stopping it), joining would deadlock: it exits. */
    if (running && !pthread_equal(pthread_self(), g_thread)) pthread_join(g_thread, NULL);
}

EXPORT void hdStopScheduler(void) { stop_scheduler(); }

EXPORT void hdSetSchedulerRate(HDulong nRate) {
    pthread_mutex_lock(&g_lock);
    if (nRate < 1 || nRate > 10000) push_error_locked(HD_INVALID_VALUE);
    else g_rate_hz = nRate;
    pthread_mutex_unlock(&g_lock);
}

static HDSchedulerHandle schedule_locked(HDSchedulerCallback pCallback, void *pUserData) {
    for (int i = 0; i < MAX_CALLBACKS; i++) {
        if (!g_callbacks[i].active) {
            g_callbacks[i].function = pCallback;
            g_callbacks[i].user_data = pUserData;
            g_callbacks[i].handle = g_next_handle++;
            g_callbacks[i].active = 1;
            return g_callbacks[i].handle;
        }
    }
    push_error_locked(HD_SCHEDULER_FULL);
    return 0;
}

static int is_active_locked(HDSchedulerHandle handle) {
    for (int i = 0; i < MAX_CALLBACKS; i++)
        if (g_callbacks[i].active && g_callbacks[i].handle == handle) return 1;
    return 0;
}

/* Priorities are accepted and ignored: the fake runs callbacks in the order they were scheduled. */
EXPORT HDSchedulerHandle hdScheduleAsynchronous(HDSchedulerCallback pCallback, void *pUserData,
                                                HDushort nPriority) {
    (void)nPriority;
    pthread_mutex_lock(&g_lock);
    HDSchedulerHandle handle = schedule_locked(pCallback, pUserData);
    pthread_mutex_unlock(&g_lock);
    return handle;
}

/* Waits (at most 2 s, to stay bounded) until the callback returns HD_CALLBACK_DONE in the servo thread. */
EXPORT void hdScheduleSynchronous(HDSchedulerCallback pCallback, void *pUserData, HDushort nPriority) {
    (void)nPriority;
    pthread_mutex_lock(&g_lock);
    if (!g_running) {
        push_error_locked(HD_INVALID_OPERATION);
        pthread_mutex_unlock(&g_lock);
        return;
    }
    HDSchedulerHandle handle = schedule_locked(pCallback, pUserData);
    struct timespec limit;
    clock_gettime(CLOCK_REALTIME, &limit);
    limit.tv_sec += 2;
    while (handle && g_running && is_active_locked(handle))
        if (pthread_cond_timedwait(&g_done, &g_lock, &limit) == ETIMEDOUT) break;
    pthread_mutex_unlock(&g_lock);
}

EXPORT void hdUnschedule(HDSchedulerHandle hHandle) {
    pthread_mutex_lock(&g_lock);
    int found = hHandle > 0 && hHandle < g_next_handle;
    for (int i = 0; i < MAX_CALLBACKS; i++)
        if (g_callbacks[i].handle == hHandle) g_callbacks[i].active = 0;
    if (!found) push_error_locked(HD_INVALID_VALUE);
    pthread_mutex_unlock(&g_lock);
}

EXPORT HDboolean hdWaitForCompletion(HDSchedulerHandle hHandle, unsigned int param) {
    (void)param; /* HD_WAIT_CHECK_STATUS only: the fake never blocks here */
    pthread_mutex_lock(&g_lock);
    HDboolean active = (HDboolean)is_active_locked(hHandle);
    pthread_mutex_unlock(&g_lock);
    return active;
}

/* ---------------------------------------------------------------- test controls (not HDAPI) */

/* Sets the stylus tip position, mm in the HDAPI frame: the translation of the transform. */
EXPORT void fake_hd_set_position(double x_mm, double y_mm, double z_mm) {
    pthread_mutex_lock(&g_lock);
    g_transform[12] = x_mm;
    g_transform[13] = y_mm;
    g_transform[14] = z_mm;
    pthread_mutex_unlock(&g_lock);
}

/* Sets the whole 4x4 transform, 16 doubles column-major as HDAPI returns it (translation at 12..14). */
EXPORT void fake_hd_set_transform(const double *transform) {
    pthread_mutex_lock(&g_lock);
    memcpy(g_transform, transform, sizeof g_transform);
    pthread_mutex_unlock(&g_lock);
}

EXPORT void fake_hd_set_gimbals(double a_rad, double b_rad, double c_rad) {
    pthread_mutex_lock(&g_lock);
    g_gimbals_rad[0] = a_rad;
    g_gimbals_rad[1] = b_rad;
    g_gimbals_rad[2] = c_rad;
    pthread_mutex_unlock(&g_lock);
}

EXPORT void fake_hd_set_joints(double a_rad, double b_rad, double c_rad) {
    pthread_mutex_lock(&g_lock);
    g_joints_rad[0] = a_rad;
    g_joints_rad[1] = b_rad;
    g_joints_rad[2] = c_rad;
    pthread_mutex_unlock(&g_lock);
}

EXPORT void fake_hd_set_buttons(int buttons) {
    pthread_mutex_lock(&g_lock);
    g_buttons = buttons;
    pthread_mutex_unlock(&g_lock);
}

EXPORT void fake_hd_set_usable_workspace(const double *box_mm) {
    pthread_mutex_lock(&g_lock);
    memcpy(g_usable_workspace_mm, box_mm, 6 * sizeof(double));
    pthread_mutex_unlock(&g_lock);
}

/* The force the motors render: the one committed by the last hdEndFrame, N in the HDAPI frame. */
EXPORT void fake_hd_get_force(double *out_n) {
    pthread_mutex_lock(&g_lock);
    copy3(out_n, g_force_committed_n);
    pthread_mutex_unlock(&g_lock);
}

EXPORT unsigned long fake_hd_callback_count(void) {
    pthread_mutex_lock(&g_lock);
    unsigned long count = g_callback_count;
    pthread_mutex_unlock(&g_lock);
    return count;
}

EXPORT unsigned long fake_hd_frame_count(void) {
    pthread_mutex_lock(&g_lock);
    unsigned long count = g_frame_count;
    pthread_mutex_unlock(&g_lock);
    return count;
}

EXPORT int fake_hd_active_callbacks(void) {
    pthread_mutex_lock(&g_lock);
    int n = 0;
    for (int i = 0; i < MAX_CALLBACKS; i++) n += g_callbacks[i].active;
    pthread_mutex_unlock(&g_lock);
    return n;
}

EXPORT int fake_hd_scheduler_running(void) {
    pthread_mutex_lock(&g_lock);
    int running = g_running;
    pthread_mutex_unlock(&g_lock);
    return running;
}

EXPORT unsigned long fake_hd_scheduler_rate(void) {
    pthread_mutex_lock(&g_lock);
    unsigned long rate = g_rate_hz;
    pthread_mutex_unlock(&g_lock);
    return rate;
}

EXPORT int fake_hd_device_open(void) {
    pthread_mutex_lock(&g_lock);
    int open = g_device_open;
    pthread_mutex_unlock(&g_lock);
    return open;
}

/* Whether capability cap (HD_FORCE_OUTPUT, ...) is enabled, without touching the error stack. */
EXPORT int fake_hd_capability_enabled(HDenum cap) {
    pthread_mutex_lock(&g_lock);
    int bit = capability_bit(cap);
    int enabled = bit >= 0 && (g_capabilities >> bit) & 1u;
    pthread_mutex_unlock(&g_lock);
    return enabled;
}

EXPORT const char *fake_hd_last_device_name(void) { return g_last_device_name; }

/* Makes the next hdInitDevice fail with this HDAPI error code (e.g. HD_COMM_ERROR 0x0302). */
EXPORT void fake_hd_fail_next_init(HDerror code) {
    pthread_mutex_lock(&g_lock);
    g_fail_next_init = code;
    pthread_mutex_unlock(&g_lock);
}

/* Pushes an error as the driver would during a frame (e.g. HD_EXCEEDED_MAX_VELOCITY 0x0203). */
EXPORT void fake_hd_push_error(HDerror code) { push_error(code); }

/* Number of errors on the stack, without popping them. */
EXPORT int fake_hd_error_count(void) {
    pthread_mutex_lock(&g_lock);
    int n = g_error_count;
    pthread_mutex_unlock(&g_lock);
    return n;
}

/* Paused, the scheduler keeps ticking but runs no callback: a stalled servo loop. */
EXPORT void fake_hd_pause_scheduler(int paused) {
    pthread_mutex_lock(&g_lock);
    g_paused = paused;
    pthread_mutex_unlock(&g_lock);
}
