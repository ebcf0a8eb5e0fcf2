/**
 * The control token (EXOASSIST_TOKEN on the server), asked for once and kept for the tab.
 *
 * Watching needs no token. When a change is refused with 401 the page opens a small dialog;
 * the token entered is kept in sessionStorage (this tab only, gone when it closes) and sent as
 * `Authorization: Bearer <token>` on changes.
 */
const KEY = "exoassist.token";

export function getToken(): string | null {
  try {
    return sessionStorage.getItem(KEY);
  } catch {
    return null;
  }
}

export function setToken(token: string | null): void {
  try {
    if (token === null || token === "") sessionStorage.removeItem(KEY);
    else sessionStorage.setItem(KEY, token);
  } catch {
    // storage disabled: the token lives until the page reloads
  }
  listeners.forEach((f) => f(token));
}

const listeners = new Set<(token: string | null) => void>();
export function onTokenChange(f: (token: string | null) => void): void {
  listeners.add(f);
}

let pending: Promise<string | null> | null = null;

/**
 * Ask the user for the token (one dialog at a time; concurrent callers share it).
 * Resolves to the token entered, or null when the user cancels.
 */
export function askToken(reason: string): Promise<string | null> {
  if (pending) return pending;
  const dialog = document.getElementById("token-dialog") as HTMLDialogElement;
  const input = document.getElementById("token-input") as HTMLInputElement;
  const why = document.getElementById("token-reason") as HTMLElement;
  why.textContent = reason;
  input.value = "";
  pending = new Promise<string | null>((resolve) => {
    const done = (value: string | null): void => {
      dialog.removeEventListener("close", onClose);
      pending = null;
      if (value !== null) setToken(value);
      resolve(value);
    };
    const onClose = (): void => {
      const v = dialog.returnValue === "ok" ? input.value.trim() : "";
      done(v === "" ? null : v);
    };
    dialog.addEventListener("close", onClose);
    dialog.showModal();
    input.focus();
  });
  return pending;
}
