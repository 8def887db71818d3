// motionparallax XY-table: an Arduino (Uno/Nano) driving one stepper axis through a STEP/DIR driver
// (A4988, DRV8825, TMC...), homing on a normally-open limit switch at the 0 mm end.  The protocol and the
// motion logic live in controller.h (shared with the host emulator); this file is only the hardware.
#include "controller.h"

const int PIN_STEP = 2, PIN_DIR = 3, PIN_ENABLE = 8, PIN_LIMIT = 9;  // CNC-shield X axis; limit to GND
const float STEPS_PER_MM = 80.0;   // 200 steps/rev x 16 microsteps / 40 mm per rev (GT2 belt, 20 teeth)
const float TRAVEL_MM = 300.0;
const float SPEED_MM_S = 20.0;

char pending[XYTABLE_LINE_MAX + 2];
size_t pending_len = 0;

struct ArduinoHal : Hal {
  void step(int dir) override {
    digitalWrite(PIN_DIR, dir > 0 ? HIGH : LOW);
    digitalWrite(PIN_STEP, HIGH);
    delayMicroseconds(2);
    digitalWrite(PIN_STEP, LOW);
  }
  bool limit() override { return digitalRead(PIN_LIMIT) == LOW; }
  void wait_us(unsigned long us) override { delayMicroseconds(us); }
  bool stop_requested() override {  // a STOP line received during a move aborts it
    while (Serial.available()) {
      char c = Serial.read();
      if (c == '\n') {
        pending[pending_len] = 0;
        bool stop = strncmp(pending, "STOP", 4) == 0;
        pending_len = 0;
        if (stop) return true;
      } else if (pending_len < XYTABLE_LINE_MAX + 1) {
        pending[pending_len++] = c;
      }
    }
    return false;
  }
};

ArduinoHal hal;
Controller controller(hal, STEPS_PER_MM, TRAVEL_MM, SPEED_MM_S);
char line[XYTABLE_LINE_MAX + 2];
size_t len = 0;
bool overflow = false;

void setup() {
  pinMode(PIN_STEP, OUTPUT);
  pinMode(PIN_DIR, OUTPUT);
  pinMode(PIN_ENABLE, OUTPUT);
  pinMode(PIN_LIMIT, INPUT_PULLUP);
  digitalWrite(PIN_ENABLE, LOW);
  Serial.begin(115200);
}

void loop() {
  while (Serial.available()) {
    char c = Serial.read();
    if (c == '\n') {
      char reply[96];
      if (overflow) {
        snprintf(reply, sizeof reply, "ERR 5 line too long");
      } else {
        line[len] = 0;
        controller.handle(line, reply, sizeof reply);
      }
      Serial.println(reply);
      len = 0;
      overflow = false;
    } else if (len < XYTABLE_LINE_MAX + 1) {
      line[len++] = c;
    } else {
      overflow = true;
    }
  }
}
