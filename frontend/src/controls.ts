/**
 * The session controls (controller, its parameters, alpha, trajectory, omega, speed, pause,
 * step, reset) bound both ways to the session state.
 *
 * Local edits are coalesced and sent as PATCH at most every 50 ms while a slider moves. Every
 * incoming state (a websocket "state" message or a PATCH answer) is applied to the controls at
 * once, except to a control the user is touching right now (pointer down, or an edit not yet
 * answered); that one catches up as soon as the user lets go.
 */
import type { ControllerField, ControllerInfo, SessionCreate, SessionPatch, SessionState } from "./generated/wire";

type Field = "controller" | "alpha" | "trajectory" | "omega" | "speed" | "paused" | "controller_params";

export interface ControlActions {
  patch(p: SessionPatch): Promise<SessionState | null>;
  reset(): Promise<void>;
  step(): Promise<void>;
  fail(message: string): void;
}

const $ = <T extends HTMLElement>(id: string): T => {
  const el = document.getElementById(id);
  if (!el) throw new Error(`missing #${id}`);
  return el as T;
};

/** Speed slider position s in [-1, 1] <-> speed 10^s in [0.1, 10]. */
export const speedFromSlider = (s: number): number => Math.round(10 ** s * 100) / 100;
export const sliderFromSpeed = (v: number): number => Math.log10(Math.min(10, Math.max(0.1, v)));

const HOLD_MS = 300; // a control is left alone this long after the user's last edit
const SEND_MS = 50; // at most one PATCH per 50 ms while dragging

export class Controls {
  private state: SessionState | null = null;
  private controllers: ControllerInfo[] = [];
  private outbox: SessionPatch = {};
  private sendTimer: number | null = null;
  private lastSend = 0;
  private inflight = 0;
  private readonly editedAt = new Map<Field, number>();
  private readonly pressed = new Set<Field>();
  private catchUp: number | null = null;

  readonly el = {
    controller: $<HTMLSelectElement>("controller"),
    alpha: $<HTMLInputElement>("alpha"),
    alphaNum: $<HTMLInputElement>("alpha-num"),
    alphaOut: $<HTMLOutputElement>("alpha-out"),
    trajectory: $<HTMLSelectElement>("trajectory"),
    omega: $<HTMLInputElement>("omega"),
    omegaNum: $<HTMLInputElement>("omega-num"),
    omegaOut: $<HTMLOutputElement>("omega-out"),
    omegaHelp: $<HTMLElement>("omega-help"),
    speed: $<HTMLInputElement>("speed"),
    speedOut: $<HTMLOutputElement>("speed-out"),
    pause: $<HTMLButtonElement>("pause"),
    step: $<HTMLButtonElement>("step"),
    reset: $<HTMLButtonElement>("reset"),
    params: $<HTMLElement>("controller-params"),
  };

  constructor(private readonly actions: ControlActions) {
    const e = this.el;
    this.slider(e.alpha, "alpha", () => {
      const v = Number(e.alpha.value);
      e.alphaNum.value = v.toFixed(2);
      e.alphaOut.value = v.toFixed(2);
      this.queue({ alpha: v });
    });
    this.number(e.alphaNum, "alpha", (v) => {
      e.alpha.value = String(v);
      e.alphaOut.value = v.toFixed(2);
      this.queue({ alpha: v });
    });
    this.slider(e.omega, "omega", () => {
      const v = Number(e.omega.value);
      e.omegaNum.value = String(v);
      e.omegaOut.value = `${v.toFixed(2)} rad/s`;
      this.queue({ omega: v });
    });
    this.number(e.omegaNum, "omega", (v) => {
      e.omega.value = String(v);
      e.omegaOut.value = `${v.toFixed(2)} rad/s`;
      this.queue({ omega: v });
    });
    this.slider(e.speed, "speed", () => {
      const v = speedFromSlider(Number(e.speed.value));
      e.speedOut.value = `${v.toFixed(2)}×`;
      this.queue({ speed: v });
    });
    e.controller.addEventListener("change", () => {
      this.touch("controller");
      // The options come from GET /api/controllers; the server checks the name again.
      this.queue({ controller: e.controller.value as SessionCreate["controller"] }, true);
    });
    e.trajectory.addEventListener("change", () => {
      this.touch("trajectory");
      this.omegaEnabled(e.trajectory.value === "I");
      this.queue({ trajectory: e.trajectory.value as "I" | "II" | "III" }, true);
    });
    e.pause.addEventListener("click", () => {
      const paused = !(this.state?.paused ?? false);
      this.touch("paused");
      this.queue({ paused }, true);
    });
    e.step.addEventListener("click", () => void this.actions.step().catch((x: unknown) => this.actions.fail(String(x))));
    e.reset.addEventListener("click", () => void this.actions.reset().catch((x: unknown) => this.actions.fail(String(x))));
  }

  setControllers(list: ControllerInfo[]): void {
    this.controllers = list;
    const sel = this.el.controller;
    const current = this.state?.controller ?? sel.value;
    sel.replaceChildren(
      ...list.map((c) => {
        const o = document.createElement("option");
        o.value = c.name;
        o.textContent = LABELS[c.name] ?? c.name;
        return o;
      }),
    );
    if (current) this.ensureOption(current);
    sel.value = current;
    this.renderParams();
  }

  /** The settings shown, as a SessionCreate-like body (for "New session"). */
  current(): SessionCreate {
    const e = this.el;
    const trajectory = e.trajectory.value as SessionCreate["trajectory"];
    return {
      controller: e.controller.value as SessionCreate["controller"],
      trajectory,
      alpha: Number(e.alpha.value),
      ...(trajectory === "I" ? { omega: Number(e.omegaNum.value || e.omega.value) } : {}),
      speed: speedFromSlider(Number(e.speed.value)),
    };
  }

  /** Apply a session state to every control nobody is touching. */
  apply(s: SessionState): void {
    this.state = s;
    const e = this.el;
    const free = (f: Field): boolean => this.isFree(f);
    if (free("controller")) {
      this.ensureOption(s.controller);
      e.controller.value = s.controller;
    }
    if (free("alpha")) {
      e.alpha.value = String(s.alpha);
      if (document.activeElement !== e.alphaNum) e.alphaNum.value = s.alpha.toFixed(2);
      e.alphaOut.value = s.alpha.toFixed(2);
    }
    if (free("trajectory")) e.trajectory.value = s.trajectory;
    if (free("omega")) {
      e.omega.value = String(s.omega);
      if (document.activeElement !== e.omegaNum) e.omegaNum.value = String(s.omega);
      e.omegaOut.value = `${s.omega.toFixed(2)} rad/s`;
    }
    this.omegaEnabled((free("trajectory") ? s.trajectory : e.trajectory.value) === "I");
    if (free("speed")) {
      e.speed.value = String(sliderFromSpeed(s.speed));
      e.speedOut.value = `${s.speed.toFixed(2)}×`;
    }
    if (free("paused")) {
      e.pause.textContent = s.paused ? "Resume" : "Pause";
      e.pause.setAttribute("aria-pressed", String(s.paused));
    }
    e.step.disabled = !s.paused || s.status === "error";
    if (free("controller_params")) this.renderParams();
    this.scheduleCatchUp();
  }

  private isFree(f: Field): boolean {
    if (this.pressed.has(f)) return false;
    if (f in this.outbox) return false;
    const at = this.editedAt.get(f);
    if (at === undefined) return true;
    const age = performance.now() - at;
    // Wait for our own PATCH answers; never hold a control for more than 2 s.
    return this.inflight === 0 ? age > HOLD_MS : age > 2000;
  }

  /** Re-apply the last state once held controls are free again. */
  private scheduleCatchUp(): void {
    if (this.catchUp !== null) return;
    const held = (["controller", "alpha", "trajectory", "omega", "speed", "paused", "controller_params"] as Field[]).some(
      (f) => !this.isFree(f),
    );
    if (!held) return;
    this.catchUp = window.setTimeout(() => {
      this.catchUp = null;
      if (this.state) this.apply(this.state);
    }, HOLD_MS / 2);
  }

  private touch(f: Field): void {
    this.editedAt.set(f, performance.now());
  }

  private slider(input: HTMLInputElement, f: Field, onInput: () => void): void {
    input.addEventListener("pointerdown", () => this.pressed.add(f));
    const release = (): void => {
      if (!this.pressed.delete(f)) return;
      this.touch(f);
      this.scheduleCatchUp();
    };
    input.addEventListener("pointerup", release);
    input.addEventListener("pointercancel", release);
    input.addEventListener("blur", release);
    input.addEventListener("input", () => {
      this.touch(f);
      onInput();
    });
  }

  private number(input: HTMLInputElement, f: Field, onValue: (v: number) => void): void {
    input.addEventListener("change", () => {
      const v = Number(input.value);
      if (input.value.trim() === "" || !Number.isFinite(v)) {
        this.actions.fail(`${f}: not a number`);
        if (this.state) this.apply(this.state);
        return;
      }
      this.touch(f);
      onValue(v);
    });
  }

  private omegaEnabled(on: boolean): void {
    const e = this.el;
    e.omega.disabled = !on;
    e.omegaNum.disabled = !on;
    e.omegaHelp.textContent = on ? "rad/s; used by Traj. I" : "rad/s; only Traj. I takes ω (Traj. III is ω = 3)";
  }

  private ensureOption(name: string): void {
    const sel = this.el.controller;
    if (![...sel.options].some((o) => o.value === name)) {
      const o = document.createElement("option");
      o.value = name;
      o.textContent = LABELS[name] ?? name;
      sel.appendChild(o);
    }
  }

  /** Queue changes; sliders send at most every SEND_MS, discrete controls at once. */
  private queue(p: SessionPatch, now = false): void {
    Object.assign(this.outbox, p);
    if (now) {
      this.flush();
      return;
    }
    if (this.sendTimer !== null) return;
    const wait = Math.max(0, SEND_MS - (performance.now() - this.lastSend));
    this.sendTimer = window.setTimeout(() => this.flush(), wait);
  }

  private flush(): void {
    if (this.sendTimer !== null) window.clearTimeout(this.sendTimer);
    this.sendTimer = null;
    const body = this.outbox;
    this.outbox = {};
    if (Object.keys(body).length === 0) return;
    const sentAt = performance.now();
    this.lastSend = sentAt;
    this.inflight++;
    // The server's answer is the truth for what we sent, unless the user changed it again since.
    const settle = (): void => {
      this.inflight--;
      for (const k of Object.keys(body) as Field[]) {
        if ((this.editedAt.get(k) ?? 0) <= sentAt && !this.pressed.has(k)) this.editedAt.delete(k);
      }
    };
    this.actions.patch(body).then(
      (s) => {
        settle();
        if (s) this.apply(s);
        else if (this.state) this.apply(this.state);
      },
      (x: unknown) => {
        settle();
        this.actions.fail(x instanceof Error ? x.message : String(x));
        // Refused: show the server's settings again, in the focused input too.
        if (this.state) this.apply(this.state);
        this.renderParams(true);
      },
    );
  }

  /** Inputs for the current controller's Config fields (from GET /api/controllers). */
  private renderParams(force = false): void {
    const box = this.el.params;
    const name = this.state?.controller ?? this.el.controller.value;
    const info = this.controllers.find((c) => c.name === name);
    const values = this.state?.controller_params ?? {};
    const fields = info?.fields ?? [];
    const details = box.closest("details");
    if (details) details.hidden = fields.length === 0;
    // Keep the inputs (and focus) when only the values changed.
    if (box.dataset.controller !== name || box.childElementCount !== fields.length) {
      box.dataset.controller = name;
      box.replaceChildren(...fields.map((f) => this.paramInput(f)));
    }
    for (const f of fields) {
      const input = box.querySelector<HTMLInputElement | HTMLSelectElement>(`[data-param="${CSS.escape(f.name)}"]`);
      if (!input || (document.activeElement === input && !force)) continue;
      const v = values[f.name] ?? f.default;
      if (input instanceof HTMLInputElement && input.type === "checkbox") input.checked = Boolean(v);
      else input.value = String(v);
    }
  }

  private paramInput(f: ControllerField): HTMLElement {
    const label = document.createElement("label");
    const unit = f.unit ? ` [${f.unit}]` : "";
    label.title = f.doc ?? "";
    const text = document.createElement("span");
    text.textContent = `${f.name}${unit}`;
    let input: HTMLInputElement | HTMLSelectElement;
    if (f.kind === "choice") {
      const sel = document.createElement("select");
      for (const opt of f.options ?? []) {
        const o = document.createElement("option");
        o.value = opt;
        o.textContent = opt;
        sel.appendChild(o);
      }
      input = sel;
    } else {
      const inp = document.createElement("input");
      if (f.kind === "bool") inp.type = "checkbox";
      else {
        inp.type = "number";
        if (f.lo !== null && f.lo !== undefined) inp.min = String(f.lo);
        if (f.hi !== null && f.hi !== undefined) inp.max = String(f.hi);
        inp.step = f.kind === "integer" ? "1" : "any";
      }
      input = inp;
    }
    input.dataset.param = f.name;
    input.setAttribute("aria-label", `${f.name}${unit}${f.doc ? ` — ${f.doc}` : ""}`);
    input.addEventListener("change", () => {
      let v: boolean | number | string;
      if (input instanceof HTMLInputElement && input.type === "checkbox") v = input.checked;
      else if (f.kind === "choice") v = input.value;
      else {
        v = Number(input.value);
        if (input.value.trim() === "" || !Number.isFinite(v)) {
          this.actions.fail(`controller_params.${f.name}: not a number`);
          return;
        }
      }
      this.touch("controller_params");
      this.queue({ controller_params: { [f.name]: v } }, true);
    });
    label.append(text, input);
    return label;
  }
}

const LABELS: Record<string, string> = {
  nmpc: "NMPC (nonlinear MPC)",
  pid: "PID",
  none: "None (passive spring)",
};
