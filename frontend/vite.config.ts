/// <reference types="vitest/config" />
// Vite build of the plot page. `npm run build` writes dist/, which `exoassist serve` serves at /.
// `npm run dev` serves the page with hot reload and forwards /api and /ws to a running
// `exoassist serve` (EXOASSIST_URL, default http://127.0.0.1:8000).
import { defineConfig } from "vite";

declare const process: { env: Record<string, string | undefined> };
const backend = process.env.EXOASSIST_URL ?? "http://127.0.0.1:8000";

export default defineConfig({
  base: "/",
  build: {
    outDir: "dist",
    emptyOutDir: true,
    target: "es2022",
    sourcemap: false,
    chunkSizeWarningLimit: 200,
  },
  server: {
    proxy: {
      "/api": backend,
      "/ws": { target: backend.replace(/^http/, "ws"), ws: true },
    },
  },
  test: {
    include: ["test/**/*.test.ts"],
    environment: "node",
  },
});
