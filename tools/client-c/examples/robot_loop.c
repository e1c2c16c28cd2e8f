/* A 1 kHz control loop in C on the posebus client: each period (absolute deadlines of
 * CLOCK_MONOTONIC) it takes the newest fused pose and acts only on a valid one.
 *
 *   robot_loop [TOOL] [ITERATIONS]      (default: pointer, 3000: three seconds)
 *
 * TOOL may be DEPLOYMENT/TOOL: a remote deployment's tool, as the Zenoh bridge imports it
 * onto this host (posebus_reader_open_remote), read and judged as a local one.
 *
 * Prints one JSON line per 50th pose sequence number it acted on ({"seq", "position_mm",
 * "orientation_wxyz", "age_ns"}) and a summary line at the end. Accepts simulated and
 * emulated devices (a demonstration: a real robot accepts POSEBUS_PROVENANCE_LIVE only). */
#define _POSIX_C_SOURCE 200809L
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "posebus_client.h"

#define PERIOD_NS 1000000ull

static void sleep_until(uint64_t t_ns) {
    struct timespec at = {(time_t)(t_ns / 1000000000ull), (long)(t_ns % 1000000000ull)};
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &at, NULL) != 0) {
    }
}

int main(int argc, char **argv) {
    const char *tool = argc > 1 ? argv[1] : "pointer";
    long iterations = argc > 2 ? strtol(argv[2], NULL, 10) : 3000;
    PosebusReaderOptions options = {0};
    options.accepted_provenance =
        POSEBUS_PROVENANCE_LIVE | POSEBUS_PROVENANCE_EMULATED | POSEBUS_PROVENANCE_SIMULATED;
    PosebusReader *reader = NULL;
    char deployment[64] = {0};
    const char *slash = strchr(tool, '/');
    enum PosebusResult opened;
    if (slash != NULL && (size_t)(slash - tool) < sizeof deployment) {
        memcpy(deployment, tool, (size_t)(slash - tool));
        opened = posebus_reader_open_remote(deployment, slash + 1, &options, &reader);
    } else {
        opened = posebus_reader_open(tool, &options, &reader);
    }
    if (opened != POSEBUS_RESULT_OK) {
        fprintf(stderr, "robot_loop: %s\n", posebus_last_error());
        return 1;
    }
    long acted = 0, not_valid = 0, no_pose = 0, errors = 0, fresh = 0;
    uint64_t deadline = posebus_now_ns();
    for (long i = 0; i < iterations; i++) {
        deadline += PERIOD_NS;
        sleep_until(deadline);
        PosebusReading r;
        switch (posebus_reader_latest_valid(reader, &r)) {
        case POSEBUS_RESULT_OK:
            acted++;
            if (r.is_new) {
                fresh++;
                if (r.pose.seq % 50 == 0) {
                    const double *p = r.pose.tracker_from_tool.position_mm;
                    const double *q = r.pose.tracker_from_tool.orientation_wxyz;
                    printf("{\"seq\": %" PRIu64 ", \"position_mm\": [%.17g, %.17g, %.17g], "
                           "\"orientation_wxyz\": [%.17g, %.17g, %.17g, %.17g], \"age_ns\": %" PRIu64 "}\n",
                           r.pose.seq, p[0], p[1], p[2], q[0], q[1], q[2], q[3], r.age_ns);
                }
            }
            break;
        case POSEBUS_RESULT_NOT_VALID:
            not_valid++;
            break;
        case POSEBUS_RESULT_NO_POSE:
            no_pose++;
            break;
        default:
            errors++;
            fprintf(stderr, "robot_loop: %s\n", posebus_last_error());
            break;
        }
    }
    printf("{\"summary\": {\"iterations\": %ld, \"acted\": %ld, \"new\": %ld, \"not_valid\": %ld, "
           "\"no_pose\": %ld, \"errors\": %ld, \"publishers\": %zu}}\n",
           iterations, acted, fresh, not_valid, no_pose, errors, posebus_reader_publishers(reader));
    posebus_reader_close(reader);
    return errors == 0 ? 0 : 1;
}
