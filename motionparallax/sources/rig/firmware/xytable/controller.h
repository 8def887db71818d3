// motionparallax XY-table firmware: the command parser and motion logic, shared by the Arduino sketch
// (xytable.ino) and the host emulator (host_main.cpp).  No Arduino headers here: the hardware is reached
// only through the Hal interface, so the same code is compiled with g++ and tested on the host.
//
// Protocol (one ASCII line per command, '\n'-terminated, at most 63 characters; replies likewise):
//   ID?          -> OK ID motionparallax-xytable <version>
//   CFG?         -> OK CFG steps_per_mm=<f> travel_mm=<f> speed_mm_s=<f>
//   HOME         -> OK HOME 0.000          drive towards the limit switch at 0 mm, then zero there
//   MOVE <mm>    -> OK MOVE <mm>           absolute move within [0, travel_mm]; needs HOME first
//   POS?         -> OK POS <mm>
//   STOP         -> OK STOP <mm>           when idle; during a move it aborts it: ERR 7 stopped at <mm>
// Errors: ERR <code> <text>
//   1 unknown command   2 bad number   3 out of range   4 not homed   5 line too long
//   6 limit switch hit  7 stopped      8 limit switch not found
#pragma once
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define XYTABLE_VERSION 1
#define XYTABLE_LINE_MAX 63

struct Hal {
  virtual void step(int dir) = 0;             // one step, dir = +1 or -1
  virtual bool limit() = 0;                   // the limit switch at the 0 mm end is pressed
  virtual void wait_us(unsigned long us) = 0; // between steps (sets the speed)
  virtual bool stop_requested() = 0;          // a STOP line arrived during a move
  virtual ~Hal() {}
};

class Controller {
 public:
  Controller(Hal& hal, float steps_per_mm, float travel_mm, float speed_mm_s)
      : hal_(hal), steps_per_mm_(steps_per_mm), travel_mm_(travel_mm), speed_mm_s_(speed_mm_s) {}

  bool homed() const { return homed_; }
  long position_steps() const { return pos_; }
  float position_mm() const { return pos_ / steps_per_mm_; }

  // Handle one command line (without the newline); write the reply (without newline) into out.
  void handle(const char* line, char* out, size_t n) {
    if (strlen(line) > XYTABLE_LINE_MAX) return err(out, n, 5, "line too long");
    char cmd[XYTABLE_LINE_MAX + 1];
    strncpy(cmd, line, sizeof cmd);
    cmd[XYTABLE_LINE_MAX] = 0;
    trim(cmd);
    char* arg = strchr(cmd, ' ');
    if (arg) { *arg++ = 0; while (*arg == ' ') arg++; }
    bool has_arg = arg && *arg;
    if (!strcmp(cmd, "ID?") && !has_arg) { snprintf(out, n, "OK ID motionparallax-xytable %d", XYTABLE_VERSION); return; }
    if (!strcmp(cmd, "CFG?") && !has_arg) {
      char a[24], b[24], c[24];
      snprintf(out, n, "OK CFG steps_per_mm=%s travel_mm=%s speed_mm_s=%s", fmt(a, steps_per_mm_), fmt(b, travel_mm_),
               fmt(c, speed_mm_s_));
      return;
    }
    if (!strcmp(cmd, "POS?") && !has_arg) return ok_pos(out, n, "POS");
    if (!strcmp(cmd, "STOP") && !has_arg) return ok_pos(out, n, "STOP");
    if (!strcmp(cmd, "HOME") && !has_arg) return home(out, n);
    if (!strcmp(cmd, "MOVE")) {
      if (!has_arg) return err(out, n, 2, "MOVE needs a position in mm");
      char* end = 0;
      double mm = strtod(arg, &end);
      if (end == arg || *end || mm != mm) return err(out, n, 2, "bad number");
      if (mm < 0 || mm > travel_mm_) {
        char t[24];
        char msg[64];
        snprintf(msg, sizeof msg, "position must be in [0, %s] mm", fmt(t, travel_mm_));
        return err(out, n, 3, msg);
      }
      if (!homed_) return err(out, n, 4, "not homed: send HOME first");
      return move(mm, out, n);
    }
    return err(out, n, 1, "unknown command");
  }

 private:
  Hal& hal_;
  float steps_per_mm_, travel_mm_, speed_mm_s_;
  long pos_ = 0;
  bool homed_ = false;

  unsigned long step_us() const { return (unsigned long)(1e6 / (speed_mm_s_ * steps_per_mm_)); }

  static void trim(char* s) {
    size_t l = strlen(s);
    while (l && (s[l - 1] == ' ' || s[l - 1] == '\r' || s[l - 1] == '\t')) s[--l] = 0;
    size_t i = 0;
    while (s[i] == ' ' || s[i] == '\t') i++;
    if (i) memmove(s, s + i, strlen(s + i) + 1);
  }
  static const char* fmt(char* buf, double v) {  // %.3f without relying on printf float support
    long m = (long)(v * 1000.0 + (v >= 0 ? 0.5 : -0.5));
    const char* sign = m < 0 ? "-" : "";
    if (m < 0) m = -m;
    snprintf(buf, 24, "%s%ld.%03ld", sign, m / 1000, m % 1000);
    return buf;
  }
  void err(char* out, size_t n, int code, const char* text) { snprintf(out, n, "ERR %d %s", code, text); }
  void ok_pos(char* out, size_t n, const char* what) {
    char b[24];
    snprintf(out, n, "OK %s %s", what, fmt(b, position_mm()));
  }
  void home(char* out, size_t n) {
    long budget = (long)((travel_mm_ + 10.0f) * steps_per_mm_);  // never drive further than the whole axis
    while (!hal_.limit()) {
      if (budget-- <= 0) return err(out, n, 8, "limit switch not found");
      if (hal_.stop_requested()) { homed_ = false; return stopped(out, n); }
      hal_.step(-1);
      hal_.wait_us(step_us());
    }
    pos_ = 0;
    homed_ = true;
    snprintf(out, n, "OK HOME 0.000");
  }
  void move(double mm, char* out, size_t n) {
    long target = (long)(mm * steps_per_mm_ + 0.5);
    while (pos_ != target) {
      if (hal_.stop_requested()) return stopped(out, n);
      int dir = target > pos_ ? 1 : -1;
      if (pos_ > 0 && hal_.limit()) {  // the switch may only close at 0 mm: something is in the way
        homed_ = false;
        char b[24], msg[64];
        snprintf(msg, sizeof msg, "limit switch hit at %s mm: HOME again", fmt(b, position_mm()));
        return err(out, n, 6, msg);
      }
      hal_.step(dir);
      pos_ += dir;
      hal_.wait_us(step_us());
    }
    char b[24];
    snprintf(out, n, "OK MOVE %s", fmt(b, position_mm()));
  }
  void stopped(char* out, size_t n) {
    char b[24], msg[48];
    snprintf(msg, sizeof msg, "stopped at %s", fmt(b, position_mm()));
    err(out, n, 7, msg);
  }
};
