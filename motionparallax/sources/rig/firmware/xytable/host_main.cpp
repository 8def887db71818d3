// Host build of the XY-table firmware: controller.h's logic against a simulated axis, speaking the
// protocol on stdin/stdout.  Built and served by motionparallax/rig/emulator.py.
//   host_main [start_mm] [steps_per_mm] [travel_mm] [speed_mm_s] [time_scale] [fault_limit_mm]
// start_mm: where the carriage physically is at power-up (unknown to the firmware until HOME);
// time_scale: real seconds per simulated second (0 = instant); fault_limit_mm: >= 0 makes the limit switch
// close within 0.5 mm of that physical position as well (a fault: something in the way).
#include <math.h>
#include <poll.h>
#include <time.h>
#include <unistd.h>

#include "controller.h"

struct SimHal : Hal {
  double physical_mm, steps_per_mm, time_scale, fault_limit_mm;
  double sim_s = 0;
  int fd_in = 0;
  char buf[256];
  size_t blen = 0;
  bool stop = false;
  void step(int dir) override { physical_mm += dir / steps_per_mm; }
  bool limit() override {
    return physical_mm <= 1e-9 || (fault_limit_mm >= 0 && fabs(physical_mm - fault_limit_mm) < 0.5);
  }
  void wait_us(unsigned long us) override {
    sim_s += us * 1e-6;
    if (time_scale > 0) {
      static double owed = 0;
      owed += us * 1e-6 * time_scale;
      if (owed > 0.001) {
        struct timespec t = {0, (long)(owed * 1e9)};
        nanosleep(&t, 0);
        owed = 0;
      }
    }
  }
  bool stop_requested() override {
    struct pollfd p = {fd_in, POLLIN, 0};
    while (poll(&p, 1, 0) > 0 && (p.revents & POLLIN)) {
      char c;
      if (read(fd_in, &c, 1) != 1) break;
      if (c == '\n') {
        buf[blen] = 0;
        if (!strncmp(buf, "STOP", 4)) stop = true;
        blen = 0;
      } else if (blen < sizeof buf - 1) {
        buf[blen++] = c;
      }
    }
    bool s = stop;
    stop = false;
    return s;
  }
};

int main(int argc, char** argv) {
  SimHal hal;
  hal.physical_mm = argc > 1 ? atof(argv[1]) : 37.5;
  hal.steps_per_mm = argc > 2 ? atof(argv[2]) : 80.0;
  double travel = argc > 3 ? atof(argv[3]) : 300.0;
  double speed = argc > 4 ? atof(argv[4]) : 20.0;
  hal.time_scale = argc > 5 ? atof(argv[5]) : 0.0;
  hal.fault_limit_mm = argc > 6 ? atof(argv[6]) : -1.0;
  Controller c(hal, hal.steps_per_mm, travel, speed);
  char line[256], reply[128];
  size_t len = 0;
  bool overflow = false;
  int ch;
  setvbuf(stdout, 0, _IONBF, 0);
  while ((ch = getchar()) != EOF) {
    if (ch == '\n') {
      if (overflow) snprintf(reply, sizeof reply, "ERR 5 line too long");
      else { line[len] = 0; c.handle(line, reply, sizeof reply); }
      printf("%s\r\n", reply);  // as Serial.println
      len = 0;
      overflow = false;
    } else if (len < XYTABLE_LINE_MAX + 1) {
      line[len++] = (char)ch;
    } else {
      overflow = true;
    }
  }
  return 0;
}
